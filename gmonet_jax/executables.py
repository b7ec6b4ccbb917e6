"""Compiled executables kept on disk: a new process runs a function it has run before on the same shapes without
tracing, lowering or compiling it.

JAX's persistent compilation cache (``inference.use_compilation_cache``) spares the *compile* of a function a
previous process compiled, but every process still traces the Python function and lowers it to HLO to find the
cache key - for the network and LGR that is most of a user's second ``register`` of new scans. :class:`Executables`
keeps the compiled executable itself (``jax.experimental.serialize_executable``) under a key of the function's
name, its static arguments, the structure, shapes and dtypes of its array arguments and the environment that
compiled it (jax / jaxlib versions, backend, device kind, CPU, ``XLA_FLAGS`` and a digest of this package's
source, so any code change or upgrade compiles afresh), and calls it. In memory it keeps what it loaded or
compiled, so a warm call costs one dictionary lookup.

A deserialized executable calls the CPU's LAPACK kernels (LGR's SVD) through function pointers that jaxlib
fills in only when it first lowers a linear-algebra operation; a process that loads an executable without having
lowered one would crash in it, so :func:`_runtime_ready` fills them first, and where this jax has no such hook
executables are kept in memory only (a slower second process, never a crash).

Files are written atomically (temporary file, then rename); a file that cannot be read back or loaded (truncated,
from another build) is compiled again and replaced, and so is one whose first run fails: on XLA's CPU backend an
executable loaded into a process that has already compiled kernels of the same names (the same function jitted
the ordinary way, as the test suite does) fails to find them ("Function ... not found"), so a stored executable's
first run in a process is finished inside the call, where such an error is caught and the function compiled here.
A fresh process - a user's ``register`` - loads them. ``folder=None`` keeps executables in memory only.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import platform
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from functools import cache
from pathlib import Path
from typing import Any

import jax
import numpy as np

__all__ = ["Executables", "environment_digest"]

logger = logging.getLogger(__name__)

_PACKAGE = Path(__file__).resolve().parent


@cache
def environment_digest() -> str:
    """What an executable compiled in this process depends on beyond its arguments, as a hex digest."""
    import jaxlib

    h = hashlib.sha256()
    for part in (jax.__version__, jaxlib.__version__, jax.default_backend(), platform.machine(),
                 os.environ.get("XLA_FLAGS", ""), *(d.device_kind for d in jax.devices())):
        h.update(part.encode() + b"\0")
    try:  # the host CPU's instruction-set flags: XLA:CPU compiles for the CPU it runs on
        flags = [line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")]
        h.update((flags[0] if flags else "").encode())
    except OSError:
        h.update(platform.processor().encode())
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


@cache
def _runtime_ready() -> bool:
    """Whether executables may be read from disk in this process (module docstring: LAPACK's kernels)."""
    try:
        from jax._src.lax.linalg import initialize_lapack
    except ImportError:
        logger.info("[cache] this jax cannot prepare LAPACK for loaded executables: keeping them in memory only")
        return False
    initialize_lapack()
    return True


def _signature(name: str, args: tuple, static: Mapping[str, Any]) -> str:
    leaves, tree = jax.tree.flatten(args)
    shapes = [(tuple(np.shape(x)), str(getattr(x, "dtype", type(x).__name__)), bool(getattr(x, "weak_type", False)))
              for x in leaves]
    text = repr((name, str(tree), shapes, sorted((k, repr(v)) for k, v in static.items()), environment_digest()))
    return hashlib.sha256(text.encode()).hexdigest()[:40]


def _compile_afresh(fn: Callable, args: tuple, static: Mapping[str, Any]):
    """``fn`` compiled here, not read from JAX's persistent cache: an executable that cache loaded lacks the
    machine code of its fused kernels when serialized again (the next process fails with "Function ... not
    found"). The switch is process-wide, so compiles through here take turns (a lock): two threads could
    otherwise leave the cache off for good."""
    with _AFRESH:
        was = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        try:
            return fn.lower(*args, **static).compile()
        finally:
            jax.config.update("jax_enable_compilation_cache", was)


_AFRESH = threading.Lock()


class Executables:
    """``Executables(folder)(name, fn, args, static)`` = ``fn(*args, **static)`` through a compiled executable
    read from ``folder`` when a previous process stored one for the same key (module docstring), else compiled
    here (and stored). ``fn``: a ``jax.jit`` function whose static arguments are exactly ``static``."""

    #: executables kept in memory (one per shape class and function: a registration uses a few)
    MEMORY_ENTRIES = 32

    def __init__(self, folder: str | Path | None):
        self.folder = None if folder is None or not _runtime_ready() else Path(folder)
        self._loaded: OrderedDict[str, Any] = OrderedDict()  # the last MEMORY_ENTRIES used, newest last
        # executables read from the folder / compiled by this object / read but unable to run (compiled again)
        self.hits = self.compiled = self.rejected = 0

    def __call__(self, name: str, fn: Callable, args: tuple, static: Mapping[str, Any] | None = None):
        static = dict(static or {})
        key = _signature(name, args, static)
        exe = self._loaded.get(key)
        if exe is not None:
            self._loaded.move_to_end(key)
            return exe(*args)
        exe = self._read(key)
        if exe is not None:
            try:  # its first run, finished here: a stored executable that cannot run is compiled again
                out = jax.block_until_ready(exe(*args))
            except jax.errors.JaxRuntimeError as e:
                logger.info(f"[cache] {key}.exe does not run here ({str(e).splitlines()[0][:120]}); compiling "
                            "it again")
                self.rejected += 1
                self._path(key).unlink(missing_ok=True)
            else:
                self.hits += 1
                self._keep(key, exe)
                return out
        exe = _compile_afresh(fn, args, static)
        self.compiled += 1
        self._write(key, exe)
        self._keep(key, exe)
        return exe(*args)

    def _keep(self, key: str, exe) -> None:
        """Keep ``exe`` in memory, dropping the least recently used beyond :attr:`MEMORY_ENTRIES`."""
        self._loaded[key] = exe
        while len(self._loaded) > self.MEMORY_ENTRIES:
            self._loaded.popitem(last=False)

    def _path(self, key: str) -> Path | None:
        return None if self.folder is None else self.folder / f"{key}.exe"

    def _read(self, key: str):
        path = self._path(key)
        if path is None or not path.is_file():
            return None
        from jax.experimental.serialize_executable import deserialize_and_load

        try:
            payload, in_tree, out_tree, ids = pickle.loads(path.read_bytes())
            by_id = {d.id: d for d in jax.devices()}
            return deserialize_and_load(payload, in_tree, out_tree, execution_devices=[by_id[i] for i in ids])
        except Exception as e:  # noqa: BLE001 - any unreadable entry is compiled again
            logger.info(f"[cache] {path.name}: not loadable ({type(e).__name__}); compiling it again")
            return None

    def _write(self, key: str, exe) -> None:
        path = self._path(key)
        if path is None:
            return
        from jax.experimental.serialize_executable import serialize

        try:
            shardings = jax.tree.leaves(exe.input_shardings)
            ids = sorted({d.id for d in shardings[0].device_set}) if shardings else [jax.devices()[0].id]
            data = pickle.dumps((*serialize(exe), ids))
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{key}.", suffix=".tmp")
        except Exception as e:  # noqa: BLE001 - a cache that cannot be written only costs the next compile
            logger.info(f"[cache] could not store {path.name} ({type(e).__name__}: {e})")
            return
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError as e:
            Path(tmp).unlink(missing_ok=True)
            logger.info(f"[cache] could not store {path.name} ({e.strerror})")
