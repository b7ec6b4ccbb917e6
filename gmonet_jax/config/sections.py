"""The configuration dataclasses: one frozen section per part of the pipeline, and ``Config`` holding them.

Every config is a frozen, hashable dataclass so it can be passed as a static argument to ``jax.jit``.
Change a field with ``dataclasses.replace(cfg, field=value)`` (or ``cfg.replace(...)``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gmonet_jax.common import Replaceable


@dataclass(frozen=True)
class DataConfig(Replaceable):
    """Host-side data pipeline: voxel pyramid, neighbour limits, labels, augmentation."""

    dataset: str = "3dmatch"  # "3dmatch" | "kitti" | "npz" | "synthetic"
    # which synthetic dataset a run without real data trains on (gmonet_jax.data.synthetic.WORLDS): "default"
    # (the demo's 10 box rooms) | "world" (150 varied rooms scanned along a hand-held path)
    synthetic_world: str = "default"
    voxel_size: float = 0.025  # input voxel (m); stage i uses voxel_size * 2**i
    num_stages: int = 4
    base_radius: float = 2.5  # r_i = base_radius * voxel_size * 2**i
    neighbor_limits: tuple[int, ...] = (38, 36, 36, 38)
    point_limit: int = 30000  # random subsample per cloud above this (training)
    fine_level: int = 0  # pyramid level carrying the fine features: the input points (paper Fig. 1; the
    # reference layout: 1, the second level)
    matching_radius: float = 0.05  # GT fine correspondences / patch overlap radius (m)
    overlap_radius: float = 0.0375  # fine overlap label radius (m)
    patch_k: int = 128  # fine points per superpoint patch (reference: 64 at level 1; at level 0 a 3DMatch superpoint
    # owns 46 points on average, 106 at the 99th percentile, 149 at most: docs/interpretation.md)
    positive_overlap: float = 0.1  # patch overlap above which a superpoint pair is positive
    max_correspondences: int = 4096  # GT fine correspondences kept per pair (padded)
    upsampling_limit: int = 1  # columns of the upsampling indices (the decoder uses column 0, the nearest)
    voxelize_input: bool = False  # grid-subsample the input at voxel_size first (level 0 = input as given when
    # False, as the reference: the 3DMatch fragments are already at 2.5 cm); set it for finer or raw data
    # padding budgets (data.pyramid.budget_ladder): size classes, each one point budget per level; the smallest
    # class that fits every level of both clouds is used. () = derived from point_limit, budget_steps, budget_ratios.
    # data.loader.calibrate_budget_ladder(source, cfg) gives a tight ladder from the data.
    budget_ladder: tuple[tuple[int, ...], ...] = ()
    budget_steps: tuple[float, ...] = (0.25, 0.375, 0.5, 0.75, 1.0)  # level-0 budgets / point_limit
    budget_ratios: tuple[float, ...] = (1.0, 0.35, 0.11, 0.035, 0.012)  # level-l budget / level-0 budget
    budget_multiple: int = 64  # every budget is rounded up to a multiple of this
    ladder_classes: int = 4  # size classes calibrated on the training data (train.py), + 2 fallback classes
    # augmentation (training only)
    augment: bool = True
    augment_rotation: bool = True  # full-range random rotation on one cloud
    # with augment_rotation: the rotation's angle about a uniformly random axis is U[0, this] degrees; 180 (the
    # default) keeps the reference's full-range Euler zyx draw. Smaller: a curriculum towards full range
    augment_rotation_deg: float = 180.0
    # a curriculum: the rotation's largest angle rises linearly from 0 to augment_rotation_deg over the first this
    # many training pairs (their position in the run, epoch x pairs + position: the same on resume); 0: none
    augment_rotation_ramp: int = 0
    augment_noise: float = 0.005  # uniform noise (U - 0.5) * augment_noise per coordinate
    augment_scale: tuple[float, float] | None = None  # KITTI: (0.8, 1.2)
    augment_shift: float | None = None  # KITTI: 2.0 (U[-shift, shift]^3)


@dataclass(frozen=True)
class ModelConfig(Replaceable):
    """KPConv backbone + geometric transformer + overlap heads (paper Sec. III-B, III-C, III-E)."""

    num_stages: int = 4
    input_dim: int = 1  # a constant 1 per point
    init_dim: int = 64
    kernel_size: int = 15
    init_radius: float = 0.0625  # base_radius * voxel_size
    init_sigma: float = 0.05  # 2 * voxel_size (KPConv linear influence extent)
    group_norm: int = 32
    encoder_channels: tuple[int, ...] = (128, 256, 512, 1024)
    fine_dim: int = 32  # output fine feature dim (paper Sec. III-A: N x 32; the reference layout: 256)
    # geometric transformer
    transformer_input_dim: int = 1024
    hidden_dim: int = 256
    output_dim: int = 256
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross", "self", "cross", "self", "cross")
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    kernel_seed: int = 0
    fine_level: int = 0  # decoder output level (must equal DataConfig.fine_level); 0: three upsampling layers
    embed_chunk: int = 64  # superpoint rows per chunk when building the geometric embedding (memory bound)
    # "chebyshev": the projected sinusoid W^T sin(t) is evaluated through its Chebyshev interpolant on the
    # range of t (exact to float32 for t_max <= ~(nodes - 16) / 0.6); "exact": sinusoid then matmul.
    embed_method: str = "chebyshev"
    embed_nodes_d: int = 48  # distance range t = delta / sigma_d up to ~50 (3DMatch: ~10 m)
    embed_nodes_a: int = 20  # angle range t = rho / sigma_a in [0, 180 / sigma_a] (12 for 15 deg)
    # "gmonet": the decoder starts from [transformer output | sigmoid(coarse overlap)] and ends in fine_dim + 1
    # channels (fine features + fine overlap logit), with the coarse overlap head (paper Fig. 1);
    # "geotransformer": the reference implementation's layout - the decoder starts from the backbone's coarse
    # features and ends in fine_dim channels, no overlap heads (overlap scores are then 1)
    layout: str = "gmonet"
    # "masked": KPConv divides by the number of valid neighbours and max-pooling ignores padding;
    # "reference": as GeoTransformer's code - KPConv divides by the neighbours whose input features sum to > 0,
    # and a max-pool row with a padding (shadow) neighbour also takes the max with 0 (docs/interpretation.md)
    conventions: str = "masked"
    # per encoder layer (order of backbone.layer_names) the (kernel_size, 3) kernel points in metres, e.g.
    # imported from a GeoTransformer checkpoint; () = generated (kpconv.kernel_points). Fixed, never trained.
    kernel_points: tuple = ()


@dataclass(frozen=True)
class PGMOConfig(Replaceable):
    """Partial graph matching optimizer on superpoints (paper Sec. III-D, Algorithm 1)."""

    alpha: float = 0.01
    epsilon: float = 0.03  # proximal (KL) weight = 1 / mirror-descent step; the final value of the schedule
    num_outer: int = 20  # K
    num_inner: int = 1  # L (Dykstra steps per outer iteration)
    epsilon_start: float | None = None  # geometric schedule epsilon_start -> epsilon over K steps; None: constant
    gw_weight: float = 0.5  # weight w of sum (C^P_ik - C^Q_jl)^2 G_ij G_kl (paper Eq. (pgmp2): 1/2)
    warm_start: bool = True  # carry the Dykstra duals across outer steps (what makes L = 1 converge)
    final_rounding: bool = True  # exact feasibility repair of the final plan (solvers.core.round_to_polytope)
    min_mass: float = 1e-3  # traced s is clamped to [min_mass, 1] * min(sum p, sum q)
    batch_method: str = "auto"  # "auto" | "vmap" | "map" | "split" for solvers.pgmo.solve_batch


@dataclass(frozen=True)
class FGMOConfig(Replaceable):
    """Mini-batch full graph matching optimizer on fine points (paper Sec. III-F)."""

    alpha: float = 0.01
    subset_size: int = 128  # m
    num_subsets: int = 8  # K
    epsilon: float = 0.1  # proximal (KL) weight; the effective entropic weight after n steps is epsilon / n
    num_outer: int = 20
    epsilon_start: float | None = None  # optional geometric schedule epsilon_start -> epsilon; None: constant
    num_inner: int = 3  # Sinkhorn/Dykstra steps per outer step (duals carried across steps)
    quad_weight: float = 1.0  # w in w/m ||C^P - G C^Q G^T||_F^2 + <C^PQ, G>
    proximal_mix: float = 1.0  # 1: proximal step G * exp(-grad/eps); 0: softassign step exp(-grad/eps)
    num_final: int = 20  # extra Sinkhorn steps on the last kernel (feasibility of the returned plan)
    polytope: str = "full"  # "full" (doubly stochastic, Def. 1's Pi(p^m, q^m)) | "sub" (Eq. (pgmp): G 1 <= 1)
    warm_start: bool = True
    min_pairs: int = 2  # subsets with fewer valid GT pairs are flagged invalid
    batch_method: str = "auto"  # "auto" | "vmap" | "map" | "split" (host-level; the mini-batch driver maps)


@dataclass(frozen=True)
class LossConfig(Replaceable):
    """Loss weights and switches (paper Sec. III-G; ablation Table II)."""

    lambda_c: float = 1.0
    lambda_f: float = 1.0
    use_circle: bool = True
    use_pgm: bool = True
    use_mbm: bool = True
    use_overlap: bool = True
    circle_pos_margin: float = 0.1
    circle_neg_margin: float = 1.4
    circle_pos_optimal: float = 0.1
    circle_neg_optimal: float = 1.4
    circle_log_scale: float = 24.0
    circle_pos_threshold: float = 0.1
    # the paper's radius sets (Sec. III-G): positives also within r_p of the anchor, negatives also beyond r_n
    # (superpoint distances under the GT transform, metres); None: no radius condition (GeoTransformer's loss,
    # the default: docs/interpretation.md). n_p: anchors sampled per side and step (0: every anchor).
    circle_pos_radius: float | None = None
    circle_neg_radius: float | None = None
    circle_anchors: int = 0
    # Schedules of the graph-matching terms (not in the paper: docs/interpretation.md, "Graph-matching schedule"):
    # a term's weight is 0 for its first ``*_warmup_steps`` optimizer steps, then rises linearly over
    # ``*_ramp_steps`` to ``*_weight``. 0 / 0 / 1 (the default): the paper's constant weight from the first step.
    pgm_warmup_steps: int = 0
    pgm_ramp_steps: int = 0
    pgm_weight: float = 1.0
    mbm_warmup_steps: int = 0
    mbm_ramp_steps: int = 0
    mbm_weight: float = 1.0


@dataclass(frozen=True)
class TrainConfig(Replaceable):
    """Optimisation schedule (paper Sec. IV-A)."""

    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    # "adam" (the paper and the reference) | "sgd" (with ``momentum``: Predator's recipe, where the paper's
    # "momentum 0.98" and KITTI's lr 5e-2 come from; docs/interpretation.md)
    optimizer: str = "adam"
    adam_b1: float = 0.9  # PyTorch's default, as the reference
    adam_b2: float = 0.999
    momentum: float = 0.98  # SGD only
    lr_decay: float = 0.95  # per `lr_decay_epochs` epochs
    lr_decay_epochs: int = 1
    grad_clip: float = 1.0
    epochs: int = 30
    batch_size: int = 1  # pairs per step (split over the data mesh axis, and over the processes of a run)
    # How the loader's pairs become steps of batch_size: "class" collects pairs of one padding budget class
    # (least padding; one process only), "sequential" takes them in order and pads each step to the smallest
    # class that holds all its pairs - the rule that gives the same global batches on any number of processes
    # (a multi-process run uses it). Identical for batch_size 1.
    grouping: str = "class"
    seed: int = 0
    max_bad_steps: int = 5  # consecutive NaN/Inf steps before stopping
    checkpoint_every: int = 1000  # steps
    max_to_keep: int = 3
    val_pairs: int = 0  # validate on at most this many pairs per epoch (0: the whole val split)
    train_pairs: int = 0  # train on a fixed subset of this many pairs spread over the source (0: all)
    val_every: int = 0  # also validate every this many steps (0: only at each epoch's end)
    # also validate on the same pairs with each source turned by a random rotation (data.sources.RotatedSource,
    # seed train.seed): metrics.jsonl's rot_* keys. Rotation robustness, which near-aligned pairs do not show
    val_rotated: bool = False
    # the validation row key that picks the best checkpoint (higher is better): "rr" (the quick registration
    # recall; the coarse precision when no pairs are registered), "coarse_precision", "rot_coarse_precision", ...
    best_metric: str = "rr"


@dataclass(frozen=True)
class EvalConfig(Replaceable):
    """Registration protocol (reference-notes section 3)."""

    samples: tuple[int, ...] = (5000, 2500, 1000, 500, 250)
    ransac_distance: float = 0.05
    ransac_n: int = 3
    ransac_iterations: int = 50000
    ransac_confidence: float = 0.999
    mutual: bool = False
    rr_threshold: float = 0.2  # gt.info criterion: error < threshold**2
    inlier_threshold: float = 0.1  # IR residual threshold (m)
    fmr_threshold: float = 0.05
    # pairs without a gt.info entry (on_missing_info="rmse"): the RMSE is taken over the source points within this
    # distance of the reference under the ground truth (m; 3DMatch's overlap radius)
    rmse_overlap_radius: float = 0.0375
    # when an estimate is reported as a registration (registration.acceptance, the same for RANSAC and LGR, at
    # ransac_distance): fewest agreeing putative matches, their smallest share of all putative matches, smallest
    # fraction of the source within the distance of the target (docs/interpretation.md, "Acceptance")
    min_inliers: int = 10
    min_inlier_ratio: float = 0.002
    min_spread: float = 0.1  # the agreeing matches' smallest principal spread / largest (0: a plane)
    min_fitness: float = 0.05
    # the contest (registration.acceptance, criterion 5): refuse when the best mirror-image transform has at least
    # max_mirror_support x the estimate's agreeing matches, or the best far motion among the rest at least
    # max_rival_support x; RANSAC with contest_iterations on the same matches (0: no contest)
    max_mirror_support: float = 0.8
    max_rival_support: float = 0.8
    contest_iterations: int = 20000
    # "ransac" (the paper's protocol: N sampled points, Open3D RANSAC) | "lgr" (local-to-global registration on
    # device, registration.lgr: every superpoint match, no sampling; the network's describer only)
    estimator: str = "ransac"
    # how LGR's groups are made: "consistency" (registration.consistency: seeded groups of length-consistent fine
    # correspondences; GMONet's layout, see docs/interpretation.md) | "patches" (one group per superpoint match,
    # registration.lgr.patch_correspondences: Sinkhorn on the patches' cosine similarities, needs trained coarse
    # matching) | "reference" (registration.lgr.register_reference: the reference's own fine matching - learnable
    # log-domain OT with dustbin on the raw fine features, mutual top-k - for imported GeoTransformer weights)
    lgr_grouping: str = "consistency"
    # consistency: points per cloud that are matched (more than a cloud has: every point), which ones - drawn in
    # proportion to the predicted overlap ("sample", interest-point sampling with a fixed seed) or the highest
    # ("overlap") - and what they are matched to: the other cloud's candidates ("candidates": one candidates x
    # candidates product) or all its points ("all"). The defaults are chosen for speed at RANSAC's recall or better;
    # 8192 / "all" matches every point both ways (docs/benchmarks.md, docs/interpretation.md)
    lgr_candidates: int = 2000
    lgr_candidate_by: str = "sample"
    lgr_match_to: str = "candidates"
    lgr_sample_seed: int = 0  # consistency, lgr_candidate_by "sample": the draw
    lgr_seeds: int = 256  # consistency: hypotheses (one per seed correspondence)
    lgr_degree_sample: int = 1024  # consistency: the (strided) correspondences each one's degree is counted over
    lgr_shortlist: int = 2048  # consistency: the best-ranked correspondences that seeds and pools come from
    # consistency: seeds are the rank's local maxima within this distance (m, ref frame) first, so the hypotheses
    # spread over the scene (0: the best ranked, wherever they are); at_voxel makes it 2 x the acceptance radius
    lgr_seed_spacing: float = 0.2
    lgr_pool: int = 64  # consistency: correspondences agreeing with a seed that are examined
    lgr_group_size: int = 16  # consistency: the best-supported pool members that make the hypothesis
    lgr_seed_by: str = "degree"  # consistency: seeds = most length-consistent ("degree") or heaviest ("weight")
    lgr_num_coarse: int = 256  # patches: superpoint matches feeding LGR (the reference's num_correspondences)
    lgr_acceptance_radius: float = 0.1  # inlier radius of the hypotheses (m; the reference: 0.1, KITTI 0.6)
    lgr_temperature: float = 0.1  # per-patch entropic OT on cosine similarities
    lgr_sinkhorn_iters: int = 10
    lgr_refinements: int = 10
    # reference: the learned dustbin score (import_state_dict reads the snapshot's optimal_transport.alpha), the
    # log-domain Sinkhorn iterations, the top-k per row / column, the probability threshold, mutual selection
    lgr_ot_alpha: float = 1.0
    lgr_ot_iters: int = 100
    lgr_topk: int = 3
    lgr_confidence: float = 0.05
    lgr_mutual: bool = True
    # the harness (registration.evaluate, estimator "lgr"): pairs whose network outputs are made before LGR
    # registers them one after another. No result depends on it; the timings do: on XLA's CPU backend the network
    # releases its temporary memory (~170 MB) after its outputs are ready, which lands on whatever runs
    # next - with chunks that is the next pair's network call, not LGR (docs/benchmarks.md). 1: pair by pair
    lgr_chunk: int = 16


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
