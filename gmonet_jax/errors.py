"""The one exception type for bad user input (a file, an option, a config value).

``InputError`` subclasses ``ValueError`` (so ``except ValueError`` still catches it). The commands in
``experiments`` print its message as one line on stderr and exit with status 2; a traceback is shown only with
``-v`` - any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input named in the message (file, command-line option, config field); not a bug in gmonet_jax."""
