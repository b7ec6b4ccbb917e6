"""The rules of ``gmonet_jax.register``'s numeric and choice arguments, in one table for the API and the commands.

``check_register_arguments(values)`` validates Python values up front (before any cloud is read or any feature
computed) and raises :class:`~gmonet_jax.errors.InputError` naming the argument; ``argparse_type(name)`` gives the
command line the same rule (``experiments/register.py``), so ``voxel=0`` and ``--fpfh-voxel 0`` are refused by one
check. Light on purpose: no JAX, no open3d (``--help`` imports it).
"""

from __future__ import annotations

import argparse
import math
import numbers
from dataclasses import dataclass
from typing import Any

from gmonet_jax.errors import InputError

__all__ = ["ESTIMATOR_NAMES", "REGISTER_RULES", "Rule", "argparse_type", "bound_problem", "check_register_arguments",
           "parse_number"]

#: the estimators' names, as ``registration.estimators.ESTIMATORS`` knows them (here: no JAX for ``--help``)
ESTIMATOR_NAMES = ("ransac", "lgr")


@dataclass(frozen=True)
class Rule:
    """One argument: ``kind`` "int" | "float" | "bool" | "choice"; numbers within [minimum, maximum]
    (``exclusive_min``: > minimum); ``optional``: None allowed (the preset's or config's value)."""

    kind: str
    minimum: float | None = None
    maximum: float | None = None
    exclusive_min: bool = False
    optional: bool = False
    choices: tuple = ()
    meaning: str = ""

    def describe(self) -> str:
        if self.kind == "bool":
            return "True or False"
        if self.kind == "choice":
            return " or ".join(repr(c) for c in self.choices)
        what = "an integer" if self.kind == "int" else "a finite number"
        bounds = []
        if self.minimum is not None:
            bounds.append(f"{'>' if self.exclusive_min else '>='} {self.minimum:g}")
        if self.maximum is not None:
            bounds.append(f"<= {self.maximum:g}")
        return what + (" " + " and ".join(bounds) if bounds else "") + (" or None" if self.optional else "")

    def problem(self, value: Any) -> str | None:
        """Why ``value`` breaks the rule, or None."""
        if value is None:
            return None if self.optional else f"must be {self.describe()}, got None"
        if self.kind == "bool":
            return None if isinstance(value, bool) else f"must be True or False, got {value!r}"
        if self.kind == "choice":
            return None if value in self.choices else f"must be {self.describe()}, got {value!r}"
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return f"must be {self.describe()}, got {type(value).__name__} {value!r}"
        if self.kind == "int" and not isinstance(value, numbers.Integral):
            return f"must be an integer, got {type(value).__name__} {value!r}"
        if not math.isfinite(float(value)):
            return f"must be a finite number, got {value!r}"
        return bound_problem(value, self.minimum, self.maximum, self.exclusive_min, shown=repr(value))


def bound_problem(value, minimum=None, maximum=None, exclusive_min: bool = False, *, shown: str) -> str | None:
    """Why the number ``value`` is below ``minimum`` (at or below it with ``exclusive_min``) or above ``maximum``,
    or None; ``shown``: the value as the message prints it (the text typed, on the command line)."""
    if minimum is not None and (value <= minimum if exclusive_min else value < minimum):
        return f"must be {'>' if exclusive_min else '>='} {minimum:g}, got {shown}"
    if maximum is not None and value > maximum:
        return f"must be <= {maximum:g}, got {shown}"
    return None


def parse_number(text: str, cast):
    """``cast(text)`` (``int`` or ``float``) for an argparse ``type=``: ``ArgumentTypeError`` when the text is not
    such a number (argparse names the option in front of the message)."""
    try:
        return cast(text)
    except ValueError:
        kind = "an integer" if cast is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None


#: ``gmonet_jax.register``'s arguments (Python names); the ``register`` command maps its options onto them
REGISTER_RULES: dict[str, Rule] = {
    "voxel": Rule("float", 0, exclusive_min=True, meaning="FPFH voxel in the clouds' unit"),
    "samples": Rule("int", 1, optional=True, meaning="interest points per cloud (None: every described point)"),
    "icp": Rule("bool"),
    "seed": Rule("int", 0),
    "distance": Rule("float", 0, exclusive_min=True, optional=True, meaning="RANSAC and acceptance distance"),
    "iterations": Rule("int", 1, optional=True, meaning="RANSAC iterations"),
    "ransac_n": Rule("int", 3, optional=True, meaning="correspondences per RANSAC hypothesis"),
    "mutual": Rule("bool"),
    "min_inliers": Rule("int", 1, optional=True),
    "min_inlier_ratio": Rule("float", 0, 1, optional=True),
    "min_spread": Rule("float", 0, 1, optional=True),
    "min_fitness": Rule("float", 0, 1, optional=True),
    "ignore_scale_mismatch": Rule("bool"),
    "estimator": Rule("choice", choices=ESTIMATOR_NAMES),
    "rotation_search": Rule("choice", choices=(1, 24, 60), optional=True),
}


def check_register_arguments(values: dict[str, Any], function: str = "register") -> None:
    """Raise :class:`InputError` for the first of ``values`` (name -> value) that breaks its rule."""
    for name, value in values.items():
        problem = REGISTER_RULES[name].problem(value)
        if problem is not None:
            raise InputError(f"{function}(): {name} {problem}")


def argparse_type(name: str, cast=None):
    """argparse ``type=`` for the command-line option of ``name``: parses the text (``cast``: default from the
    rule) and applies the rule; argparse names the option in front of the message."""
    rule = REGISTER_RULES[name]
    cast = cast or (int if rule.kind == "int" else float)

    def parse(text: str):
        value = parse_number(text, cast)
        problem = rule.problem(value)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)
        return value

    return parse
