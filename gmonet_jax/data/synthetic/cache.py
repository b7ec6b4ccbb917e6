"""Dataset directories written atomically and the user cache they live in; shared by the synthetic indoor
(:mod:`gmonet_jax.data.synthetic`) and outdoor (:mod:`gmonet_jax.data.synthetic.lidar`) generators."""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

logger = logging.getLogger(__name__)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(out: str | Path, log=None) -> list[Path]:
    """Delete the temporary ``.<name>.partial-<pid>-*`` siblings of ``out`` left by killed generator runs (their
    process is gone; folders of the older, pid-less naming when over an hour old). Returns what was removed."""
    out = Path(out)
    removed = []
    if not out.parent.is_dir():
        return removed
    for p in out.parent.glob(f".{out.name}.partial-*"):
        if not p.is_dir():
            continue
        tag = p.name[len(f".{out.name}.partial-"):].split("-", 1)[0]
        stale = (not _pid_alive(int(tag))) if tag.isdigit() else (time.time() - p.stat().st_mtime > 3600)
        if stale:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            if log is not None:
                log(f"removed {p}, left by an interrupted run")
    return removed


def write_directory_atomically(out: str | Path, fill, *, replace: bool = False) -> Path:
    """Create the new directory ``out`` by ``fill(tmp)`` into a temporary sibling that is renamed at the end.

    An interrupted or failing ``fill`` leaves nothing behind (a kill -9 leaves the temporary folder, which the
    next call removes: it is named after its process). Raises FileExistsError when ``out`` exists, unless
    ``replace`` (the old directory is then swapped out only once the new one is complete, and deleted).
    """
    out = Path(out)
    if out.exists() and not replace:
        raise FileExistsError(f"generate_dataset: output directory already exists: {out} (remove it or choose "
                              "another --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out, log=logger.warning)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
    try:
        fill(tmp)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-old-", dir=out.parent))
            os.replace(out, old / "data")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def cache_base_dir() -> Path:
    """``$GMONET_CACHE`` (default ``~/.cache/gmonet_jax``): where the default datasets are generated."""
    base = os.environ.get("GMONET_CACHE")
    return Path(base).expanduser() if base else Path.home() / ".cache" / "gmonet_jax"


def ensure_dataset(root: Path, is_complete: Callable[[Path], bool], generate: Callable[[], Path], what: str,
                   info_file: str) -> Path:
    """Return ``root`` when ``is_complete(root)``, else ``generate()`` (which writes ``root``) and return its root.

    A ``root`` that exists but is neither complete nor empty raises FileExistsError naming ``what`` and the
    ``info_file`` it lacks, instead of being overwritten; an empty one is removed first. When ``generate`` fails
    because another process wrote ``root`` meanwhile, that complete dataset is returned.
    """
    if is_complete(root):
        return root
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists but is not a complete {what} (no {info_file}); remove it or pass "
                              "another root")
    if root.exists():
        root.rmdir()
    try:
        return generate()
    except (FileExistsError, OSError):
        if is_complete(root):  # another process finished first
            return root
        raise
