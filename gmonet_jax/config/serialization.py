"""A Config as a JSON-ready dict and back, including the configs (checkpoints, runs) earlier versions wrote."""

from __future__ import annotations

import dataclasses

from gmonet_jax.config.sections import SECTIONS, Config


def config_to_dict(cfg: Config) -> dict:
    """JSON-ready nested dict of a Config (tuples become lists)."""
    return dataclasses.asdict(cfg)


def _tuples(value):
    """Lists as tuples, recursively (configs are hashable: nested tuples, e.g. ladders or kernel points)."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list | tuple) else value


def config_from_dict(d: dict) -> Config:
    """Inverse of :func:`config_to_dict`; unknown keys raise ValueError naming them (stale checkpoints)."""

    def build(cls, values):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(values) - set(fields)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown config fields {sorted(unknown)}")
        kwargs = {}
        for name, value in values.items():
            sub = SECTIONS.get(name) if cls is Config else None
            if sub is not None:
                kwargs[name] = build(sub, value)
            elif isinstance(value, list):
                kwargs[name] = _tuples(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)

    loss = d.get("loss")
    if isinstance(loss, dict) and "circle_anchors" not in loss:  # written before the radius sets were read:
        d = {**d, "loss": {k: v for k, v in loss.items()  # its radii (Predator's point-level values) were
                           if k not in ("circle_pos_radius", "circle_neg_radius")}}  # inert; keep them so
        loss = d["loss"]
    if isinstance(loss, dict) and any(k.startswith("gm_") for k in loss):  # one schedule for both terms, before
        loss = dict(loss)  # each term had its own (gm_warmup_steps, gm_ramp_steps, gm_weight)
        for old, new in (("gm_warmup_steps", "warmup_steps"), ("gm_ramp_steps", "ramp_steps"), ("gm_weight", "weight")):
            if old in loss:
                value = loss.pop(old)
                loss.setdefault(f"pgm_{new}", value)
                loss.setdefault(f"mbm_{new}", value)
        d = {**d, "loss": loss}
    return build(Config, d)
