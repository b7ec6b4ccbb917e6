"""The configuration dataclasses: one frozen section per part of the pipeline, and ``Config`` holding them.

Every config is a frozen, hashable dataclass so it can be passed as a static argument to ``jax.jit``.
Change a field with ``dataclasses.replace(cfg, field=value)`` (or ``cfg.replace(...)``). Each section field is
declared ``name: type = rule(default, check)``: what :func:`gmonet_jax.config.check_config` requires of its value
stands beside it (``ANY_VALUE``: any value of the declared type); the checks across fields are in ``validation``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gmonet_jax.common import Replaceable
from gmonet_jax.config.rules import (
    ALL_AT_LEAST_1,
    ALL_POSITIVE,
    ANY_VALUE,
    AT_LEAST_1,
    DECAY,
    FRACTION,
    NON_NEGATIVE,
    POSITIVE,
    UNIT,
    Check,
    at_least,
    in_interval,
    one_of,
    or_none,
    rule,
)

BATCH_METHODS = one_of("auto", "vmap", "map", "split")  # solvers.core's batching of one solver over pairs


@dataclass(frozen=True)
class DataConfig(Replaceable):
    """Host-side data pipeline: voxel pyramid, neighbour limits, labels, augmentation."""

    dataset: str = rule("3dmatch", one_of("3dmatch", "kitti", "npz", "synthetic"))
    # which synthetic dataset a run without real data trains on (gmonet_jax.data.synthetic.WORLDS): "default"
    # (the original generator's 10 box rooms) | "demo" (30 varied rooms scanned along a hand-held path: cpu_demo)
    # | "world" (150 such rooms: indoor_cpu)
    synthetic_world: str = rule("default", one_of("default", "demo", "world"))
    voxel_size: float = rule(0.025, POSITIVE)  # input voxel (m); stage i uses voxel_size * 2**i
    num_stages: int = rule(4, AT_LEAST_1)
    base_radius: float = rule(2.5, POSITIVE)  # r_i = base_radius * voxel_size * 2**i
    # one entry per stage (checked across fields), or () to calibrate them
    neighbor_limits: tuple[int, ...] = rule((38, 36, 36, 38), ALL_AT_LEAST_1)
    point_limit: int = rule(30000, AT_LEAST_1)  # random subsample per cloud above this (training)
    # pyramid level carrying the fine features: the input points (paper Fig. 1; the reference layout: 1, the second
    # level); checked across fields: a level of the pyramid, equal to ModelConfig.fine_level
    fine_level: int = rule(0, NON_NEGATIVE)
    matching_radius: float = rule(0.05, POSITIVE)  # GT fine correspondences / patch overlap radius (m)
    overlap_radius: float = rule(0.0375, POSITIVE)  # fine overlap label radius (m)
    # fine points per superpoint patch (reference: 64 at level 1; at level 0 a 3DMatch superpoint owns 46 points on
    # average, 106 at the 99th percentile, 149 at most: docs/interpretation.md)
    patch_k: int = rule(128, AT_LEAST_1)
    positive_overlap: float = rule(0.1, UNIT)  # patch overlap above which a superpoint pair is positive
    max_correspondences: int = rule(4096, AT_LEAST_1)  # GT fine correspondences kept per pair (padded)
    # columns of the upsampling indices (the decoder uses column 0, the nearest)
    upsampling_limit: int = rule(1, AT_LEAST_1)
    # grid-subsample the input at voxel_size first (level 0 = input as given when False, as the reference: the
    # 3DMatch fragments are already at 2.5 cm); set it for finer or raw data
    voxelize_input: bool = rule(False, ANY_VALUE)
    # padding budgets (data.pyramid.budget_ladder): size classes, each one point budget per level; the smallest
    # class that fits every level of both clouds is used. () = derived from point_limit, budget_steps, budget_ratios.
    # data.loader.calibrate_budget_ladder(source, cfg) gives a tight ladder from the data.
    budget_ladder: tuple[tuple[int, ...], ...] = rule((), ANY_VALUE)
    budget_steps: tuple[float, ...] = rule((0.25, 0.375, 0.5, 0.75, 1.0), ALL_POSITIVE)  # level-0 budgets / point_limit
    # level-l budget / level-0 budget
    budget_ratios: tuple[float, ...] = rule((1.0, 0.35, 0.11, 0.035, 0.012), ALL_POSITIVE)
    budget_multiple: int = rule(64, AT_LEAST_1)  # every budget is rounded up to a multiple of this
    # size classes calibrated on the training data (gmonet_jax.train), + 2 fallback classes
    ladder_classes: int = rule(4, AT_LEAST_1)
    # augmentation (training only)
    augment: bool = rule(True, ANY_VALUE)
    augment_rotation: bool = rule(True, ANY_VALUE)  # full-range random rotation on one cloud
    # with augment_rotation: the rotation's angle about a uniformly random axis is U[0, this] degrees; 180 (the
    # default) keeps the reference's full-range Euler zyx draw. Smaller: a curriculum towards full range
    augment_rotation_deg: float = rule(180.0, in_interval(0, 180))
    # a curriculum: the rotation's largest angle rises linearly from 0 to augment_rotation_deg over the first this
    # many training pairs (their position in the run, epoch x pairs + position: the same on resume); 0: none
    augment_rotation_ramp: int = rule(0, NON_NEGATIVE)
    augment_noise: float = rule(0.005, NON_NEGATIVE)  # uniform noise (U - 0.5) * augment_noise per coordinate
    augment_scale: tuple[float, float] | None = rule(  # KITTI: (0.8, 1.2)
        None, Check(lambda v: v is None or 0 < v[0] <= v[1], "must be None or 0 < low <= high"))
    augment_shift: float | None = rule(None, or_none(NON_NEGATIVE))  # KITTI: 2.0 (U[-shift, shift]^3)


@dataclass(frozen=True)
class ModelConfig(Replaceable):
    """KPConv backbone + geometric transformer + overlap heads (paper Sec. III-B, III-C, III-E)."""

    num_stages: int = rule(4, AT_LEAST_1)  # equal to DataConfig.num_stages (checked across fields)
    input_dim: int = rule(1, AT_LEAST_1)  # a constant 1 per point
    init_dim: int = rule(64, AT_LEAST_1)
    kernel_size: int = rule(15, AT_LEAST_1)
    init_radius: float = rule(0.0625, POSITIVE)  # base_radius * voxel_size
    init_sigma: float = rule(0.05, POSITIVE)  # 2 * voxel_size (KPConv linear influence extent)
    group_norm: int = rule(32, AT_LEAST_1)
    encoder_channels: tuple[int, ...] = rule((128, 256, 512, 1024), ALL_AT_LEAST_1)  # one entry per stage
    # output fine feature dim (paper Sec. III-A: N x 32; the reference layout: 256)
    fine_dim: int = rule(32, AT_LEAST_1)
    # geometric transformer
    transformer_input_dim: int = rule(1024, AT_LEAST_1)
    hidden_dim: int = rule(256, AT_LEAST_1)  # divisible by num_heads (checked across fields)
    output_dim: int = rule(256, AT_LEAST_1)
    num_heads: int = rule(4, AT_LEAST_1)
    blocks: tuple[str, ...] = rule(("self", "cross", "self", "cross", "self", "cross"), Check(
        lambda v: len(v) > 0 and all(b in ("self", "cross") for b in v),
        "must be a non-empty list of 'self' / 'cross'"))
    sigma_d: float = rule(0.2, POSITIVE)
    sigma_a: float = rule(15.0, POSITIVE)
    angle_k: int = rule(3, AT_LEAST_1)
    reduction_a: str = rule("max", one_of("max", "mean"))
    kernel_seed: int = rule(0, ANY_VALUE)
    # decoder output level (must equal DataConfig.fine_level); 0: three upsampling layers
    fine_level: int = rule(0, NON_NEGATIVE)
    # superpoint rows per chunk when building the geometric embedding (memory bound)
    embed_chunk: int = rule(64, AT_LEAST_1)
    # "chebyshev": the projected sinusoid W^T sin(t) is evaluated through its Chebyshev interpolant on the
    # range of t (exact to float32 for t_max <= ~(nodes - 16) / 0.6); "exact": sinusoid then matmul.
    embed_method: str = rule("chebyshev", one_of("chebyshev", "exact"))
    # "chebyshev": r (N, N, hidden_dim) of a cloud is built once and shared by the self-attention layers when it
    # takes at most this many MiB (float32, padded N), else rebuilt tile by tile inside each layer's scores and
    # never stored (memory O(N^2) instead of O(N^2 hidden_dim)); 0: never stored. Speed only: same values.
    embed_share_mib: float = rule(256.0, NON_NEGATIVE)
    embed_nodes_d: int = rule(48, AT_LEAST_1)  # distance range t = delta / sigma_d up to ~50 (3DMatch: ~10 m)
    embed_nodes_a: int = rule(20, AT_LEAST_1)  # angle range t = rho / sigma_a in [0, 180 / sigma_a] (12 for 15 deg)
    # "gmonet": the decoder starts from [transformer output | sigmoid(coarse overlap)] and ends in fine_dim + 1
    # channels (fine features + fine overlap logit), with the coarse overlap head (paper Fig. 1);
    # "geotransformer": the reference implementation's layout - the decoder starts from the backbone's coarse
    # features and ends in fine_dim channels, no overlap heads (overlap scores are then 1; loss.use_overlap false)
    layout: str = rule("gmonet", one_of("gmonet", "geotransformer"))
    # "masked": KPConv divides by the number of valid neighbours and max-pooling ignores padding;
    # "reference": as GeoTransformer's code - KPConv divides by the neighbours whose input features sum to > 0,
    # and a max-pool row with a padding (shadow) neighbour also takes the max with 0 (docs/interpretation.md)
    conventions: str = rule("masked", one_of("masked", "reference"))
    # per encoder layer (order of backbone.layer_names) the (kernel_size, 3) kernel points in metres, e.g.
    # imported from a GeoTransformer checkpoint; () = generated (kpconv.kernel_points). Fixed, never trained.
    # Its layer count is checked across fields.
    kernel_points: tuple = rule((), ANY_VALUE)


@dataclass(frozen=True)
class PGMOConfig(Replaceable):
    """Partial graph matching optimizer on superpoints (paper Sec. III-D, Algorithm 1)."""

    alpha: float = rule(0.01, NON_NEGATIVE)
    # proximal (KL) weight = 1 / mirror-descent step; the final value of the schedule
    epsilon: float = rule(0.03, POSITIVE)
    num_outer: int = rule(20, AT_LEAST_1)  # K
    num_inner: int = rule(1, AT_LEAST_1)  # L (Dykstra steps per outer iteration)
    # geometric schedule epsilon_start -> epsilon over K steps; None: constant
    epsilon_start: float | None = rule(None, or_none(POSITIVE))
    # weight w of sum (C^P_ik - C^Q_jl)^2 G_ij G_kl (paper Eq. (pgmp2): 1/2)
    gw_weight: float = rule(0.5, NON_NEGATIVE)
    # carry the Dykstra duals across outer steps (what makes L = 1 converge)
    warm_start: bool = rule(True, ANY_VALUE)
    # exact feasibility repair of the final plan (solvers.core.round_to_polytope)
    final_rounding: bool = rule(True, ANY_VALUE)
    min_mass: float = rule(1e-3, UNIT)  # traced s is clamped to [min_mass, 1] * min(sum p, sum q)
    batch_method: str = rule("auto", BATCH_METHODS)  # for solvers.pgmo.solve_batch


@dataclass(frozen=True)
class FGMOConfig(Replaceable):
    """Mini-batch full graph matching optimizer on fine points (paper Sec. III-F)."""

    alpha: float = rule(0.01, NON_NEGATIVE)
    subset_size: int = rule(128, at_least(2))  # m
    num_subsets: int = rule(8, AT_LEAST_1)  # K
    # proximal (KL) weight; the effective entropic weight after n steps is epsilon / n
    epsilon: float = rule(0.1, POSITIVE)
    num_outer: int = rule(20, AT_LEAST_1)
    # optional geometric schedule epsilon_start -> epsilon; None: constant
    epsilon_start: float | None = rule(None, or_none(POSITIVE))
    # Sinkhorn/Dykstra steps per outer step (duals carried across steps)
    num_inner: int = rule(3, AT_LEAST_1)
    quad_weight: float = rule(1.0, NON_NEGATIVE)  # w in w/m ||C^P - G C^Q G^T||_F^2 + <C^PQ, G>
    # 1: proximal step G * exp(-grad/eps); 0: softassign step exp(-grad/eps)
    proximal_mix: float = rule(1.0, FRACTION)
    # extra Sinkhorn steps on the last kernel (feasibility of the returned plan)
    num_final: int = rule(20, NON_NEGATIVE)
    # "full" (doubly stochastic, Def. 1's Pi(p^m, q^m)) | "sub" (Eq. (pgmp): G 1 <= 1)
    polytope: str = rule("full", one_of("full", "sub"))
    warm_start: bool = rule(True, ANY_VALUE)
    min_pairs: int = rule(2, AT_LEAST_1)  # subsets with fewer valid GT pairs are flagged invalid
    batch_method: str = rule("auto", BATCH_METHODS)  # host-level; the mini-batch driver maps


@dataclass(frozen=True)
class LossConfig(Replaceable):
    """Loss weights and switches (paper Sec. III-G; ablation Table II)."""

    lambda_c: float = rule(1.0, NON_NEGATIVE)
    lambda_f: float = rule(1.0, NON_NEGATIVE)
    use_circle: bool = rule(True, ANY_VALUE)
    use_pgm: bool = rule(True, ANY_VALUE)
    use_mbm: bool = rule(True, ANY_VALUE)
    use_overlap: bool = rule(True, ANY_VALUE)  # false with model.layout "geotransformer" (no overlap heads)
    circle_pos_margin: float = rule(0.1, ANY_VALUE)
    circle_neg_margin: float = rule(1.4, ANY_VALUE)
    circle_pos_optimal: float = rule(0.1, ANY_VALUE)
    circle_neg_optimal: float = rule(1.4, ANY_VALUE)
    circle_log_scale: float = rule(24.0, POSITIVE)
    circle_pos_threshold: float = rule(0.1, UNIT)
    # the paper's radius sets (Sec. III-G): positives also within r_p of the anchor, negatives also beyond r_n >= r_p
    # (superpoint distances under the GT transform, metres); None: no radius condition (GeoTransformer's loss,
    # the default: docs/interpretation.md). n_p: anchors sampled per side and step (0: every anchor).
    circle_pos_radius: float | None = rule(None, or_none(POSITIVE))
    circle_neg_radius: float | None = rule(None, or_none(POSITIVE))
    circle_anchors: int = rule(0, NON_NEGATIVE)
    # Schedules of the graph-matching terms (not in the paper: docs/interpretation.md, "Graph-matching schedule"):
    # a term's weight is 0 for its first ``*_warmup_steps`` optimizer steps, then rises linearly over
    # ``*_ramp_steps`` to ``*_weight``. 0 / 0 / 1 (the default): the paper's constant weight from the first step.
    pgm_warmup_steps: int = rule(0, NON_NEGATIVE)
    pgm_ramp_steps: int = rule(0, NON_NEGATIVE)
    pgm_weight: float = rule(1.0, NON_NEGATIVE)
    mbm_warmup_steps: int = rule(0, NON_NEGATIVE)
    mbm_ramp_steps: int = rule(0, NON_NEGATIVE)
    mbm_weight: float = rule(1.0, NON_NEGATIVE)
    # The fine circle loss L_c (the paper's commented-out fine-feature loss; not in its total): what supervises the
    # fine features where L_mbm is off - the ablation's baseline and pgm variants (docs/interpretation.md,
    # "Ablation baseline"). Positives within pos_radius under the GT transform, negatives beyond neg_radius
    # (metres; Predator's 3DMatch radii), over ``fine_circle_points`` GT correspondences drawn per pair and step.
    use_fine_circle: bool = rule(False, ANY_VALUE)
    fine_circle_points: int = rule(256, AT_LEAST_1)
    fine_circle_pos_radius: float = rule(0.0375, POSITIVE)
    fine_circle_neg_radius: float = rule(0.1, POSITIVE)


@dataclass(frozen=True)
class TrainConfig(Replaceable):
    """Optimisation schedule (paper Sec. IV-A)."""

    learning_rate: float = rule(1e-4, POSITIVE)
    weight_decay: float = rule(1e-6, NON_NEGATIVE)
    # "adam" (the paper and the reference) | "sgd" (with ``momentum``: Predator's recipe, where the paper's
    # "momentum 0.98" and KITTI's lr 5e-2 come from; docs/interpretation.md)
    optimizer: str = rule("adam", one_of("adam", "sgd"))
    adam_b1: float = rule(0.9, DECAY)  # PyTorch's default, as the reference
    adam_b2: float = rule(0.999, DECAY)
    momentum: float = rule(0.98, DECAY)  # SGD only
    lr_decay: float = rule(0.95, UNIT)  # per `lr_decay_epochs` epochs
    lr_decay_epochs: int = rule(1, AT_LEAST_1)
    grad_clip: float = rule(1.0, NON_NEGATIVE)
    epochs: int = rule(30, AT_LEAST_1)
    # pairs per step (split over the data mesh axis, and over the processes of a run)
    batch_size: int = rule(1, AT_LEAST_1)
    # How the loader's pairs become steps of batch_size: "class" collects pairs of one padding budget class
    # (least padding; one process only), "sequential" takes them in order and pads each step to the smallest
    # class that holds all its pairs - the rule that gives the same global batches on any number of processes
    # (a multi-process run uses it). Identical for batch_size 1.
    grouping: str = rule("class", one_of("class", "sequential"))
    seed: int = rule(0, ANY_VALUE)
    max_bad_steps: int = rule(5, AT_LEAST_1)  # consecutive NaN/Inf steps before stopping
    checkpoint_every: int = rule(1000, AT_LEAST_1)  # steps
    max_to_keep: int = rule(3, AT_LEAST_1)
    # validate on at most this many pairs per epoch (0: the whole val split)
    val_pairs: int = rule(0, NON_NEGATIVE)
    # train on a fixed subset of this many pairs spread over the source (0: all)
    train_pairs: int = rule(0, NON_NEGATIVE)
    val_every: int = rule(0, NON_NEGATIVE)  # also validate every this many steps (0: only at each epoch's end)
    # also validate on the same pairs with each source turned by a random rotation (data.sources.RotatedSource,
    # seed train.seed): metrics.jsonl's rot_* keys. Rotation robustness, which near-aligned pairs do not show
    val_rotated: bool = rule(False, ANY_VALUE)
    # the validation row key that picks the best checkpoint (higher is better): "rr" (the quick registration
    # recall; the coarse precision when no pairs are registered), "coarse_precision", "rot_coarse_precision", ...
    best_metric: str = rule("rr", Check(lambda v: isinstance(v, str) and v.strip() != "", "must name a validation key"))


@dataclass(frozen=True)
class EvalConfig(Replaceable):
    """Registration protocol (reference-notes section 3)."""

    samples: tuple[int, ...] = rule((5000, 2500, 1000, 500, 250), Check(
        lambda v: len(v) > 0 and all(x >= 1 for x in v), "must be non-empty, entries >= 1"))
    ransac_distance: float = rule(0.05, POSITIVE)
    ransac_n: int = rule(3, at_least(3))
    ransac_iterations: int = rule(50000, AT_LEAST_1)
    ransac_confidence: float = rule(0.999, UNIT)
    mutual: bool = rule(False, ANY_VALUE)
    rr_threshold: float = rule(0.2, POSITIVE)  # gt.info criterion: error < threshold**2
    inlier_threshold: float = rule(0.1, POSITIVE)  # IR residual threshold (m)
    fmr_threshold: float = rule(0.05, POSITIVE)
    # pairs without a gt.info entry (on_missing_info="rmse"): the RMSE is taken over the source points within this
    # distance of the reference under the ground truth (m; 3DMatch's overlap radius)
    rmse_overlap_radius: float = rule(0.0375, POSITIVE)
    # when an estimate is reported as a registration (registration.acceptance, the same for RANSAC and LGR, at
    # ransac_distance): fewest agreeing putative matches, their smallest share of all putative matches, smallest
    # fraction of the source within the distance of the target (docs/interpretation.md, "Acceptance")
    min_inliers: int = rule(10, AT_LEAST_1)
    min_inlier_ratio: float = rule(0.002, FRACTION)
    min_spread: float = rule(0.1, FRACTION)  # the agreeing matches' smallest principal spread / largest (0: a plane)
    min_fitness: float = rule(0.05, FRACTION)
    # the contest (registration.acceptance, criterion 5): refuse when the best mirror-image transform has at least
    # max_mirror_support x the estimate's agreeing matches, or the best far motion among the rest at least
    # max_rival_support x; RANSAC with contest_iterations on the same matches (0: no contest)
    max_mirror_support: float = rule(0.8, POSITIVE)
    max_rival_support: float = rule(0.8, POSITIVE)
    contest_iterations: int = rule(20000, NON_NEGATIVE)
    # "ransac" (the paper's protocol: N sampled points, Open3D RANSAC) | "lgr" (local-to-global registration on
    # device, registration.lgr: every superpoint match, no sampling; the network's describer only)
    estimator: str = rule("ransac", one_of("ransac", "lgr"))
    # "lgr" only: the source is also turned by every rotation of a finite group of this order (1: off; 24: the
    # cube's, every rotation within 63 degrees of one; 60: the icosahedron's, within 45), the network and LGR run
    # on each turned copy and the estimate with the most LGR inliers is kept - for scans in arbitrary frames with
    # a model that matches only within a limited relative rotation (docs/interpretation.md, "Rotation search").
    # Costs that many network calls per pair
    rotation_search: int = rule(1, Check(lambda v: v in (1, 24, 60), "must be 1 (off), 24 or 60"))
    # how LGR's groups are made: "consistency" (registration.lgr.consistency: seeded groups of length-consistent fine
    # correspondences; GMONet's layout, see docs/interpretation.md) | "patches" (one group per superpoint match,
    # registration.lgr.patch_correspondences: Sinkhorn on the patches' cosine similarities, needs trained coarse
    # matching) | "reference" (registration.lgr.register_reference: the reference's own fine matching - learnable
    # log-domain OT with dustbin on the raw fine features, mutual top-k - for imported GeoTransformer weights)
    lgr_grouping: str = rule("consistency", one_of("consistency", "patches", "reference"))
    # consistency: points per cloud that are matched (more than a cloud has: every point), which ones - drawn in
    # proportion to the predicted overlap ("sample", interest-point sampling with a fixed seed) or the highest
    # ("overlap") - and what they are matched to: the other cloud's candidates ("candidates": one candidates x
    # candidates product) or all its points ("all"). The defaults are chosen for speed at RANSAC's recall or better;
    # 8192 / "all" matches every point both ways (docs/benchmarks.md, docs/interpretation.md)
    lgr_candidates: int = rule(2000, AT_LEAST_1)
    lgr_candidate_by: str = rule("sample", one_of("overlap", "sample"))
    lgr_match_to: str = rule("candidates", one_of("all", "candidates"))
    lgr_sample_seed: int = rule(0, NON_NEGATIVE)  # consistency, lgr_candidate_by "sample": the draw
    lgr_seeds: int = rule(256, AT_LEAST_1)  # consistency: hypotheses (one per seed correspondence)
    # consistency: the (strided) correspondences each one's degree is counted over
    lgr_degree_sample: int = rule(1024, AT_LEAST_1)
    # consistency: the best-ranked correspondences that seeds and pools come from
    lgr_shortlist: int = rule(2048, AT_LEAST_1)
    # consistency: seeds are the rank's local maxima within this distance (m, ref frame) first, so the hypotheses
    # spread over the scene (0: the best ranked, wherever they are); at_voxel makes it 2 x the acceptance radius
    lgr_seed_spacing: float = rule(0.2, NON_NEGATIVE)
    lgr_pool: int = rule(64, AT_LEAST_1)  # consistency: correspondences agreeing with a seed that are examined
    lgr_group_size: int = rule(16, AT_LEAST_1)  # consistency: the best-supported pool members that make the hypothesis
    # consistency: seeds = most length-consistent ("degree") or heaviest ("weight")
    lgr_seed_by: str = rule("degree", one_of("degree", "weight"))
    # patches: superpoint matches feeding LGR (the reference's num_correspondences)
    lgr_num_coarse: int = rule(256, AT_LEAST_1)
    # inlier radius of the hypotheses (m; the reference: 0.1, KITTI 0.6)
    lgr_acceptance_radius: float = rule(0.1, POSITIVE)
    lgr_temperature: float = rule(0.1, POSITIVE)  # per-patch entropic OT on cosine similarities
    lgr_sinkhorn_iters: int = rule(10, AT_LEAST_1)
    lgr_refinements: int = rule(10, NON_NEGATIVE)
    # reference: the learned dustbin score (import_state_dict reads the snapshot's optimal_transport.alpha), the
    # log-domain Sinkhorn iterations, the top-k per row / column, the probability threshold, mutual selection
    lgr_ot_alpha: float = rule(1.0, ANY_VALUE)
    lgr_ot_iters: int = rule(100, AT_LEAST_1)
    lgr_topk: int = rule(3, AT_LEAST_1)
    lgr_confidence: float = rule(0.05, NON_NEGATIVE)
    lgr_mutual: bool = rule(True, ANY_VALUE)
    # the harness (registration.evaluate, estimator "lgr"): pairs whose network outputs are made before LGR
    # registers them one after another. No result depends on it; the timings do: on XLA's CPU backend the network
    # releases its temporary memory (~170 MB) after its outputs are ready, which lands on whatever runs
    # next - with chunks that is the next pair's network call, not LGR (docs/benchmarks.md). 1: pair by pair
    lgr_chunk: int = rule(16, AT_LEAST_1)


def with_learned_eval(ev: EvalConfig, stored: EvalConfig) -> EvalConfig:
    """``ev`` (a protocol's settings) with the evaluation fields that are learned weights of a checkpoint taken
    from its ``stored`` ones: ``lgr_ot_alpha``, the dustbin score of an imported GeoTransformer model."""
    return ev.replace(lgr_ot_alpha=stored.lgr_ot_alpha)


# Solver temperatures used in training (every preset). The solvers' own defaults (PGMOConfig() eps 0.03,
# FGMOConfig() eps 0.1) solve standalone problems accurately but, unrolled over K = 20 steps, give a near-hard
# plan whose gradients are ~100x the other losses' and point against the circle loss; measured with
# experiments.loss_gradients, see docs/interpretation.md ("Solver temperature in training").
TRAIN_PGMO_EPSILON = 1.0
TRAIN_FGMO_EPSILON = 1.0


@dataclass(frozen=True)
class Config(Replaceable):
    """A whole configuration: its preset name and one section per part of the pipeline (:data:`SECTIONS`)."""

    name: str = "3dmatch"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pgmo: PGMOConfig = field(default_factory=lambda: PGMOConfig(epsilon=TRAIN_PGMO_EPSILON))
    fgmo: FGMOConfig = field(default_factory=lambda: FGMOConfig(epsilon=TRAIN_FGMO_EPSILON))
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


#: Config's section names -> their dataclasses, in Config's field order.
SECTIONS = {
    "data": DataConfig,
    "model": ModelConfig,
    "pgmo": PGMOConfig,
    "fgmo": FGMOConfig,
    "loss": LossConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
}


def config_differences(a: Config, b: Config) -> list[tuple[str, str, Any, Any]]:
    """``(section, field, a's value, b's value)`` for every field in which two configs differ."""
    out = []
    for sec in SECTIONS:
        sa, sb = getattr(a, sec), getattr(b, sec)
        for f in dataclasses.fields(sa):
            va, vb = getattr(sa, f.name), getattr(sb, f.name)
            if va != vb:
                out.append((sec, f.name, va, vb))
    return out
