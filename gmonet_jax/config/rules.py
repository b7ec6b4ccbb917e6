"""How a config field declares what its value must satisfy: ``name: type = rule(default, check)``.

The check travels in the field's metadata (``dataclasses.field(metadata=...)``), so a field's rule is written on
the field's own line; :func:`gmonet_jax.config.validation.check_config` reads them back with :func:`rules_of`.
Every field of a section names a check, :data:`ANY_VALUE` included, so a field without one is a visible choice.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

_KEY = "gmonet_jax.config.check"


class Check(NamedTuple):
    """``predicate(value)`` is true for a valid value (a ``TypeError`` counts as false); else the problem reads
    ``requirement``, e.g. ``"must be > 0"``."""

    predicate: Callable[[Any], bool]
    requirement: str


#: The explicit "no rule": every value of the field's declared type is valid (flags, seeds, margins), or what the
#: field must satisfy depends on other fields (validation.check_config's rules across fields).
ANY_VALUE = Check(lambda v: True, "any value of its declared type")


def rule(default: Any, check: Check) -> Any:
    """A dataclass field with ``default`` whose value must pass ``check`` (:data:`ANY_VALUE`: no rule)."""
    if not isinstance(check, Check):
        raise TypeError(f"rule(default, check): check must be a Check (ANY_VALUE for none), got {check!r}")
    return dataclasses.field(default=default, metadata={_KEY: check})


def check_of(f: dataclasses.Field) -> Check | None:
    """The check a field was declared with by :func:`rule`; None for a field declared without one."""
    return f.metadata.get(_KEY)


def rules_of(cls) -> dict[str, Check]:
    """``field name -> check`` of a section's fields that have a rule (not :data:`ANY_VALUE`), in field order."""
    return {f.name: c for f in dataclasses.fields(cls) if (c := check_of(f)) is not None and c is not ANY_VALUE}


def at_least(low) -> Check:
    return Check(lambda v: v >= low, f"must be >= {low}")


def in_interval(low, high, *, low_open: bool = False, high_open: bool = False) -> Check:
    """``low <= v <= high``, with ``<`` at an open end; the requirement reads ``must be in [low, high)`` etc."""

    def inside(v):
        return (low < v if low_open else low <= v) and (v < high if high_open else v <= high)

    return Check(inside, f"must be in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}")


def one_of(*names: str) -> Check:
    return Check(lambda v: v in names, f"must be one of {list(names)}")


def or_none(check: Check) -> Check:
    """``check``, or None: ``must be > 0`` becomes ``must be None or > 0``."""
    return Check(lambda v: v is None or check.predicate(v), check.requirement.replace("must be", "must be None or", 1))


POSITIVE = Check(lambda v: v > 0, "must be > 0")
NON_NEGATIVE = Check(lambda v: v >= 0, "must be >= 0")
AT_LEAST_1 = at_least(1)
UNIT = in_interval(0, 1, low_open=True)  # (0, 1]: a share that cannot be empty
FRACTION = in_interval(0, 1)  # [0, 1]
DECAY = in_interval(0, 1, high_open=True)  # [0, 1): a moment or momentum coefficient
ALL_AT_LEAST_1 = Check(lambda v: all(x >= 1 for x in v), "every entry must be >= 1")
ALL_POSITIVE = Check(lambda v: all(x > 0 for x in v), "every entry must be > 0")
