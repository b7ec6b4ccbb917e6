"""Two small helpers every layer uses: the ``replace`` of the frozen config dataclasses, and a log that says nothing.

Kept here, below everything else (it imports nothing from the package), so that the config modules of the
network, of the synthetic datasets and of the commands share one definition.
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["Replaceable", "quiet"]


class Replaceable:
    """Mixin of the frozen config dataclasses: ``cfg.replace(field=value)`` (a new instance, the others kept) and
    ``to_dict()`` (``dataclasses.asdict``)."""

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def quiet(*_args, **_kwargs) -> None:
    """A ``log`` that drops its message (a process other than the first, or a quiet caller)."""
