"""Validation: every field's rule (declared beside the field, ``sections``) and the rules across fields; one
``section.field = value: requirement`` line per problem."""

from __future__ import annotations

from types import MappingProxyType

from gmonet_jax.config.rules import Check, rules_of
from gmonet_jax.config.sections import SECTIONS, Config
from gmonet_jax.errors import InputError

#: (section, field) -> (predicate, what it requires) of every field that has a rule, in Config's section and field
#: order; read from the fields' own declarations (``rule(default, check)``), checked by :func:`check_config`.
FIELD_RULES: MappingProxyType[tuple[str, str], Check] = MappingProxyType(
    {(sec, name): check for sec, cls in SECTIONS.items() for name, check in rules_of(cls).items()})


def check_config(cfg: Config) -> list[str]:
    """Every problem with ``cfg``, one ``section.field = value: requirement`` line each (empty when valid): the
    fields' own rules first, then the rules across fields."""
    return _field_problems(cfg) + _problems_across_fields(cfg)


def _field_problems(cfg: Config) -> list[str]:
    problems = []
    for (sec, name), (pred, text) in FIELD_RULES.items():
        value = getattr(getattr(cfg, sec), name)
        try:
            ok = bool(pred(value))
        except TypeError:
            ok = False
        if not ok:
            problems.append(f"{sec}.{name} = {value!r}: {text}")
    return problems


def _problems_across_fields(cfg: Config) -> list[str]:
    """Stage counts, fine levels, radius sets, per-stage tuples, overlap heads, attention heads."""
    problems = []
    d, m = cfg.data, cfg.model
    if m.num_stages != d.num_stages:
        problems.append(f"model.num_stages = {m.num_stages} and data.num_stages = {d.num_stages} must be equal")
    if m.fine_level != d.fine_level:
        problems.append(f"model.fine_level = {m.fine_level} and data.fine_level = {d.fine_level} must be equal")
    if not 0 <= d.fine_level < d.num_stages:
        problems.append(f"data.fine_level = {d.fine_level}: must be a level of the pyramid, 0..{d.num_stages - 1}")
    lc = cfg.loss
    if lc.circle_pos_radius is not None and lc.circle_neg_radius is not None \
            and lc.circle_neg_radius < lc.circle_pos_radius:
        problems.append(f"loss.circle_neg_radius = {lc.circle_neg_radius} is below loss.circle_pos_radius = "
                        f"{lc.circle_pos_radius} (negatives lie beyond the positives' radius)")
    if lc.fine_circle_neg_radius < lc.fine_circle_pos_radius:
        problems.append(f"loss.fine_circle_neg_radius = {lc.fine_circle_neg_radius} is below "
                        f"loss.fine_circle_pos_radius = {lc.fine_circle_pos_radius} (negatives lie beyond the "
                        "positives' radius)")
    if len(m.encoder_channels) != m.num_stages:
        problems.append(f"model.encoder_channels has {len(m.encoder_channels)} entries, model.num_stages is "
                        f"{m.num_stages}")
    if d.neighbor_limits and len(d.neighbor_limits) != d.num_stages:
        problems.append(f"data.neighbor_limits has {len(d.neighbor_limits)} entries, data.num_stages is "
                        f"{d.num_stages} (or give () to calibrate them)")
    if m.kernel_points and len(m.kernel_points) != 2 + 3 * (m.num_stages - 1):
        problems.append(f"model.kernel_points has {len(m.kernel_points)} layers, the encoder has "
                        f"{2 + 3 * (m.num_stages - 1)}")
    if m.layout == "geotransformer" and cfg.loss.use_overlap:
        problems.append("model.layout = 'geotransformer' has no overlap heads: set loss.use_overlap = false")
    if m.num_heads >= 1 and m.hidden_dim % m.num_heads:
        problems.append(f"model.hidden_dim = {m.hidden_dim} must be divisible by model.num_heads = {m.num_heads}")
    return problems


def validate_config(cfg: Config, source: str = "config") -> Config:
    """``cfg`` when :func:`check_config` finds nothing; else :class:`InputError` listing every problem."""
    problems = check_config(cfg)
    if problems:
        raise InputError(f"{source}: invalid configuration: " + "; ".join(problems))
    return cfg
