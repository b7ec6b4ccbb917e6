"""Shared command-line plumbing for the experiments: config overrides and data-source selection."""

from __future__ import annotations

import argparse
import ast
import dataclasses
from pathlib import Path

from gmonet_jax.config import Config, get_config


def comma_list(cast, what: str):
    """argparse type: a comma-separated list of ``cast`` values (e.g. ``comma_list(int, "integers")``)."""

    def parse(text: str) -> tuple:
        try:
            vals = tuple(cast(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
        if not vals:
            raise argparse.ArgumentTypeError("empty list")
        return vals

    return parse


def add_override_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
        help="override a config field, e.g. --set train.learning_rate=1e-3 --set loss.use_pgm=False "
             "--set model.fine_dim=32 (repeatable; values are Python literals)")


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply ``section.field=value`` strings to a Config; errors name the bad override."""
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise SystemExit(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. train.learning_rate=1e-3")
        key, raw = item.split("=", 1)
        section, name = key.split(".", 1)
        if not hasattr(cfg, section) or not dataclasses.is_dataclass(getattr(cfg, section)):
            sections = [f.name for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(getattr(cfg, f.name))]
            raise SystemExit(f"--set {item!r}: unknown section {section!r}; choose one of {sections}")
        sub = getattr(cfg, section)
        names = [f.name for f in dataclasses.fields(sub)]
        if name not in names:
            raise SystemExit(f"--set {item!r}: {section} has no field {name!r}; fields: {', '.join(names)}")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw  # a bare string
        if isinstance(value, list):
            value = tuple(value)
        cfg = cfg.replace(**{section: sub.replace(**{name: value})})
    return cfg


def build_config(preset: str, overrides: list[str], epochs: int | None = None, extra_presets=None) -> Config:
    """Preset (``extra_presets``: command-specific name -> factory, tried first) + overrides + epochs."""
    extra = extra_presets or {}
    try:
        cfg = extra[preset]() if preset in extra else get_config(preset)
    except ValueError as e:
        more = f" (or one of {sorted(extra)})" if extra else ""
        raise SystemExit(f"--preset: {e}{more}") from None
    cfg = apply_overrides(cfg, overrides)
    if epochs is not None:
        if epochs < 1:
            raise SystemExit(f"--epochs must be >= 1, got {epochs}")
        cfg = cfg.replace(train=cfg.train.replace(epochs=epochs))
    return cfg


def looks_like_3dmatch(root: Path) -> bool:
    return (root / "metadata").is_dir() and (root / "data").is_dir()


def shout(lines: list[str], log=print) -> None:
    """A boxed, impossible-to-miss message."""
    width = max(len(line) for line in lines) + 4
    log("=" * width)
    for line in lines:
        log(f"| {line.ljust(width - 4)} |")
    log("=" * width)
