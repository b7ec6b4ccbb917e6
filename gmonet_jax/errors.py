"""The one exception type for bad user input (a file, an option, a config value).

``InputError`` subclasses ``ValueError`` (so ``except ValueError`` still catches it). The commands in
``experiments`` print its message as one line on stderr and exit with status 2; a traceback is shown only with
``-v`` - any other exception is a bug and keeps its traceback. :class:`UnsafePickleError` (a refused pickle) lives
here too, so that code catching bad input need not import the readers.
"""

from __future__ import annotations

import pickle
from pathlib import Path


class InputError(ValueError):
    """Bad input named in the message (file, command-line option, config field); not a bug in gmonet_jax."""


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle referenced a global outside the allow-list (it could run code); raised by
    :class:`gmonet_jax.data.io.RestrictedUnpickler`."""


def require_file(path, what: str, folder_hint: str = ""):
    """``Path(path)`` when it is a file; a folder -> :class:`InputError`, missing -> ``FileNotFoundError``, both
    naming ``what`` and the path (``folder_hint`` says what to give instead of a folder)."""

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected {what}{folder_hint}")
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path
