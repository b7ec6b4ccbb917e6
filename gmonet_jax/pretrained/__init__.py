"""Trained weights shipped with the package, loaded by name: ``checkpoint="indoor"`` wherever a checkpoint is taken
(``gmonet_jax.register``, ``register --checkpoint indoor``, ``eval_3dmatch --checkpoint indoor``).

Each is a ``.npz`` export (``checkpoint.export_numpy``: flat arrays + the config they were trained with) in this
folder. What each model is - data, preset, steps, wall time, results, limits, licence - is in docs/models.md.
A path that exists always wins over a name.
"""

from __future__ import annotations

from pathlib import Path

from gmonet_jax.errors import InputError

__all__ = ["SHIPPED", "is_shipped_name", "resolve_checkpoint", "shipped_path"]

#: name -> (file in this folder, one line on what it is)
SHIPPED: dict[str, tuple[str, str]] = {
    "indoor": ("indoor.npz", "GMONet trained on the synthetic indoor world on a 2-core CPU (docs/models.md)"),
}

_HERE = Path(__file__).resolve().parent


def shipped_path(name: str, folder: Path | None = None) -> Path:
    """The file of shipped model ``name``; :class:`InputError` when the name is unknown or this installation lacks
    the file."""
    if name not in SHIPPED:
        raise InputError(f"no shipped model named {name!r}; shipped: {', '.join(sorted(SHIPPED))}")
    path = (folder or _HERE) / SHIPPED[name][0]
    if not path.is_file():
        raise InputError(f"shipped model {name!r}: {path} is missing from this installation")
    return path


def is_shipped_name(value) -> bool:
    """Whether ``value`` names a shipped model rather than a path (a path that exists is never a name)."""
    return isinstance(value, str | Path) and str(value) in SHIPPED and not Path(value).exists()


def resolve_checkpoint(value, folder: Path | None = None):
    """``value`` itself, or the file of the shipped model it names."""
    return shipped_path(str(value), folder) if is_shipped_name(value) else value
