"""Validation: every field's rule and the rules across fields; one ``section.field = value: requirement`` line
per problem."""

from __future__ import annotations

from gmonet_jax.config.sections import Config
from gmonet_jax.errors import InputError


def _rule(pred, text):
    return pred, text


_POS = _rule(lambda v: v > 0, "must be > 0")
_NONNEG = _rule(lambda v: v >= 0, "must be >= 0")
_GE1 = _rule(lambda v: v >= 1, "must be >= 1")
_UNIT = _rule(lambda v: 0 < v <= 1, "must be in (0, 1]")
_ALL_GE1 = _rule(lambda v: all(x >= 1 for x in v), "every entry must be >= 1")
_ALL_POS = _rule(lambda v: all(x > 0 for x in v), "every entry must be > 0")


def _one_of(*names):
    return _rule(lambda v: v in names, f"must be one of {list(names)}")


#: (section, field) -> (predicate, what it requires); checked by :func:`check_config`.
FIELD_RULES: dict[tuple[str, str], tuple] = {
    ("data", "dataset"): _one_of("3dmatch", "kitti", "npz", "synthetic"),
    ("data", "synthetic_world"): _one_of("default", "world"),
    ("data", "voxel_size"): _POS, ("data", "num_stages"): _GE1, ("data", "base_radius"): _POS,
    ("data", "neighbor_limits"): _ALL_GE1, ("data", "point_limit"): _GE1, ("data", "fine_level"): _NONNEG,
    ("data", "matching_radius"): _POS, ("data", "overlap_radius"): _POS, ("data", "patch_k"): _GE1,
    ("data", "positive_overlap"): _UNIT, ("data", "max_correspondences"): _GE1, ("data", "upsampling_limit"): _GE1,
    ("data", "budget_steps"): _ALL_POS, ("data", "budget_ratios"): _ALL_POS, ("data", "budget_multiple"): _GE1,
    ("data", "ladder_classes"): _GE1, ("data", "augment_noise"): _NONNEG,
    ("data", "augment_rotation_deg"): _rule(lambda v: 0 <= v <= 180, "must be in [0, 180]"),
    ("data", "augment_rotation_ramp"): _NONNEG,
    ("data", "augment_scale"): _rule(lambda v: v is None or 0 < v[0] <= v[1], "must be None or 0 < low <= high"),
    ("data", "augment_shift"): _rule(lambda v: v is None or v >= 0, "must be None or >= 0"),
    ("model", "num_stages"): _GE1, ("model", "input_dim"): _GE1, ("model", "init_dim"): _GE1,
    ("model", "kernel_size"): _GE1, ("model", "init_radius"): _POS, ("model", "init_sigma"): _POS,
    ("model", "group_norm"): _GE1, ("model", "encoder_channels"): _ALL_GE1, ("model", "fine_dim"): _GE1,
    ("model", "transformer_input_dim"): _GE1, ("model", "hidden_dim"): _GE1, ("model", "output_dim"): _GE1,
    ("model", "num_heads"): _GE1,
    ("model", "blocks"): _rule(lambda v: len(v) > 0 and all(b in ("self", "cross") for b in v),
                               "must be a non-empty list of 'self' / 'cross'"),
    ("model", "sigma_d"): _POS, ("model", "sigma_a"): _POS, ("model", "angle_k"): _GE1,
    ("model", "reduction_a"): _one_of("max", "mean"), ("model", "fine_level"): _NONNEG,
    ("model", "embed_chunk"): _GE1, ("model", "embed_method"): _one_of("chebyshev", "exact"),
    ("model", "embed_nodes_d"): _GE1, ("model", "embed_nodes_a"): _GE1,
    ("model", "layout"): _one_of("gmonet", "geotransformer"), ("model", "conventions"): _one_of("masked", "reference"),
    ("loss", "lambda_c"): _NONNEG, ("loss", "lambda_f"): _NONNEG, ("loss", "circle_log_scale"): _POS,
    ("loss", "circle_pos_radius"): _rule(lambda v: v is None or v > 0, "must be None or > 0"),
    ("loss", "circle_neg_radius"): _rule(lambda v: v is None or v > 0, "must be None or > 0"),
    ("loss", "circle_anchors"): _NONNEG,
    ("loss", "pgm_warmup_steps"): _NONNEG, ("loss", "pgm_ramp_steps"): _NONNEG, ("loss", "pgm_weight"): _NONNEG,
    ("loss", "mbm_warmup_steps"): _NONNEG, ("loss", "mbm_ramp_steps"): _NONNEG, ("loss", "mbm_weight"): _NONNEG,
    ("loss", "circle_pos_threshold"): _UNIT,
    ("train", "learning_rate"): _POS, ("train", "weight_decay"): _NONNEG,
    ("train", "optimizer"): _one_of("adam", "sgd"),
    ("train", "grouping"): _one_of("class", "sequential"),
    ("train", "best_metric"): _rule(lambda v: isinstance(v, str) and v.strip() != "", "must name a validation key"),
    ("eval", "rmse_overlap_radius"): _POS, ("eval", "min_inliers"): _GE1,
    ("eval", "min_inlier_ratio"): _rule(lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("eval", "min_fitness"): _rule(lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("eval", "min_spread"): _rule(lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("eval", "max_mirror_support"): _POS, ("eval", "max_rival_support"): _POS, ("eval", "contest_iterations"): _NONNEG,
    ("train", "adam_b1"): _rule(lambda v: 0 <= v < 1, "must be in [0, 1)"),
    ("train", "adam_b2"): _rule(lambda v: 0 <= v < 1, "must be in [0, 1)"),
    ("train", "momentum"): _rule(lambda v: 0 <= v < 1, "must be in [0, 1)"), ("train", "lr_decay"): _UNIT,
    ("train", "lr_decay_epochs"): _GE1, ("train", "grad_clip"): _NONNEG, ("train", "epochs"): _GE1,
    ("train", "batch_size"): _GE1, ("train", "max_bad_steps"): _GE1, ("train", "checkpoint_every"): _GE1,
    ("train", "max_to_keep"): _GE1, ("train", "val_pairs"): _NONNEG, ("train", "train_pairs"): _NONNEG,
    ("train", "val_every"): _NONNEG,
    ("eval", "samples"): _rule(lambda v: len(v) > 0 and all(x >= 1 for x in v), "must be non-empty, entries >= 1"),
    ("eval", "ransac_distance"): _POS, ("eval", "ransac_n"): _rule(lambda v: v >= 3, "must be >= 3"),
    ("eval", "ransac_iterations"): _GE1, ("eval", "ransac_confidence"): _UNIT, ("eval", "rr_threshold"): _POS,
    ("eval", "inlier_threshold"): _POS, ("eval", "fmr_threshold"): _POS,
    ("eval", "estimator"): _one_of("ransac", "lgr"), ("eval", "lgr_num_coarse"): _GE1,
    ("eval", "lgr_grouping"): _one_of("consistency", "patches", "reference"),
    ("eval", "lgr_ot_iters"): _GE1, ("eval", "lgr_topk"): _GE1, ("eval", "lgr_confidence"): _NONNEG,
    ("eval", "lgr_candidates"): _GE1, ("eval", "lgr_candidate_by"): _one_of("overlap", "sample"),
    ("eval", "lgr_match_to"): _one_of("all", "candidates"), ("eval", "lgr_sample_seed"): _NONNEG,
    ("eval", "lgr_seeds"): _GE1, ("eval", "lgr_degree_sample"): _GE1, ("eval", "lgr_shortlist"): _GE1,
    ("eval", "lgr_seed_spacing"): _NONNEG,
    ("eval", "lgr_seed_by"): _one_of("degree", "weight"), ("eval", "lgr_pool"): _GE1,
    ("eval", "lgr_group_size"): _GE1, ("eval", "lgr_chunk"): _GE1,
    ("eval", "lgr_acceptance_radius"): _POS, ("eval", "lgr_temperature"): _POS, ("eval", "lgr_sinkhorn_iters"): _GE1,
    ("eval", "lgr_refinements"): _NONNEG,
}
for _sec in ("pgmo", "fgmo"):
    FIELD_RULES.update({
        (_sec, "alpha"): _NONNEG, (_sec, "epsilon"): _POS, (_sec, "num_outer"): _GE1, (_sec, "num_inner"): _GE1,
        (_sec, "epsilon_start"): _rule(lambda v: v is None or v > 0, "must be None or > 0"),
        (_sec, "batch_method"): _one_of("auto", "vmap", "map", "split"),
    })
FIELD_RULES.update({
    ("pgmo", "gw_weight"): _NONNEG, ("pgmo", "min_mass"): _UNIT,
    ("fgmo", "subset_size"): _rule(lambda v: v >= 2, "must be >= 2"), ("fgmo", "num_subsets"): _GE1,
    ("fgmo", "quad_weight"): _NONNEG, ("fgmo", "proximal_mix"): _rule(lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("fgmo", "num_final"): _NONNEG, ("fgmo", "polytope"): _one_of("full", "sub"), ("fgmo", "min_pairs"): _GE1,
})


def check_config(cfg: Config) -> list[str]:
    """Every problem with ``cfg``, one ``section.field = value: requirement`` line each (empty when valid)."""
    problems = []
    for (sec, name), (pred, text) in FIELD_RULES.items():
        value = getattr(getattr(cfg, sec), name)
        try:
            ok = bool(pred(value))
        except TypeError:
            ok = False
        if not ok:
            problems.append(f"{sec}.{name} = {value!r}: {text}")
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
