"""Typed overrides: ``section.field=value`` from the command line (``--set``), parsed to the field's declared type."""

from __future__ import annotations

import ast
import math
import types
import typing
from typing import Any

from gmonet_jax.config.sections import SECTIONS, Config
from gmonet_jax.errors import InputError

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _literal(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return text


def convert_value(value: Any, hint: Any, what: str) -> Any:
    """``value`` (a string from the command line or a parsed Python literal) as the declared type ``hint``.

    bool: true/false/yes/no/on/off in any case, 1/0; int: integers only; float: finite numbers; str: as given;
    ``tuple[X, ...]``: "1,2,3", "(1, 2, 3)", "[1, 2, 3]" or a single value; ``X | None``: "none"/"null" too.
    Raises :class:`InputError` naming ``what`` (e.g. ``--set train.learning_rate=abc``) and the expected type.
    """
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in args if a is not type(None)]
        if type(None) in args and (value is None or (isinstance(value, str) and value.strip().lower()
                                                     in ("none", "null"))):
            return None
        errors = []
        for m in members:
            try:
                return convert_value(value, m, what)
            except InputError as e:
                errors.append(str(e))
        raise InputError(errors[0] if len(errors) == 1 else f"{what}: expected one of {hint}, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            text = value.strip()
            if text in ("", "()", "[]"):
                value = ()
            elif text[0] in "([":
                value = _literal(text)
                if isinstance(value, str):
                    raise InputError(f"{what}: cannot read {text!r} as a tuple")
            else:
                value = [_literal(v.strip()) for v in text.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            value = (value,)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert_value(v, args[0], f"{what} (element {i})") for i, v in enumerate(value))
        if len(value) != len(args):
            raise InputError(f"{what}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(convert_value(v, a, f"{what} (element {i})") for i, (v, a) in enumerate(zip(value, args,
                                                                                                 strict=True)))
    if hint is bool:
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in _TRUE:
            return True
        if text in _FALSE:
            return False
        raise InputError(f"{what}: expected a boolean (true/false, 1/0), got {value!r}")
    if hint is int:
        if isinstance(value, str):
            value = _literal(value.strip())
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise InputError(f"{what}: expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, str):
            try:
                value = float(value.strip())
            except ValueError:
                raise InputError(f"{what}: expected a number, got {value!r}") from None
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise InputError(f"{what}: expected a finite number, got {value!r}")
    if hint is str:
        text = str(value)
        if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
            text = text[1:-1]
        return text
    raise InputError(f"{what}: fields of type {hint} cannot be set from the command line")


def apply_override(cfg: Config, item: str) -> Config:
    """``cfg`` with one ``section.field=value`` applied, the value parsed to the field's declared type."""
    what = f"--set {item}"
    if "=" not in item or "." not in item.split("=", 1)[0]:
        raise InputError(f"{what}: expected SECTION.FIELD=VALUE, e.g. train.learning_rate=1e-3")
    key, raw = item.split("=", 1)
    section, name = (s.strip() for s in key.split(".", 1))
    if section not in SECTIONS:
        raise InputError(f"{what}: unknown section {section!r}; choose one of {list(SECTIONS)}")
    sub = getattr(cfg, section)
    hints = _field_types(type(sub))
    if name not in hints:
        raise InputError(f"{what}: {section} has no field {name!r}; fields: {', '.join(hints)}")
    value = convert_value(raw, hints[name], what)
    return cfg.replace(**{section: sub.replace(**{name: value})})
