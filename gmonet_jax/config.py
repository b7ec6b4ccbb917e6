"""Frozen configuration dataclasses and named presets.

Every config is a frozen, hashable dataclass so it can be passed as a static argument to ``jax.jit``.
Change a field with ``dataclasses.replace(cfg, field=value)`` (or ``cfg.replace(...)``). Presets:

* ``3dmatch``  - the paper / GeoTransformer settings for 3DMatch (4 stages, 0.025 m voxel).
* ``kitti``    - the outdoor settings (5 stages, 0.3 m voxel).
* ``cpu_demo`` - a reduced 3DMatch-like model that trains in minutes on a laptop CPU.
* ``test``     - a tiny model for unit tests.
* ``geotransformer_3dmatch`` / ``geotransformer_kitti`` - the reference implementation's own network
  (``ModelConfig.layout = "geotransformer"``: no overlap heads, decoder from the backbone's coarse features), the
  layout GeoTransformer's released weights import into.

The numbers come from ``shared/docs/reference-notes.md`` section 1 (reference implementations) and the
GMONet paper Sec. IV-A; deviations are documented in ``docs/interpretation.md``.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from gmonet_jax.common import Replaceable
from gmonet_jax.errors import InputError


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


def _3dmatch() -> Config:
    return Config(name="3dmatch")


def _kitti() -> Config:
    voxel = 0.3
    return Config(
        name="kitti",
        data=DataConfig(
            dataset="kitti",
            voxel_size=voxel,
            num_stages=5,
            base_radius=4.25,
            # calibrated from data (80th percentile), see data.pyramid.calibrate_neighbor_limits
            neighbor_limits=(),
            matching_radius=0.3,  # the paper's 30 cm: one fine-level voxel (the reference: 0.6 m at its level 1)
            overlap_radius=0.45,
            patch_k=256,  # the reference: 128 at level 1; level 0 holds ~4x the points per superpoint
            augment_noise=0.01,
            augment_scale=(0.8, 1.2),
            augment_shift=2.0,
            budget_ratios=(1.0, 0.5, 0.22, 0.085, 0.032),  # seq-05 pair at 0.3 m: 0.43 / 0.18 / 0.066 / 0.024
        ),
        model=ModelConfig(
            num_stages=5,
            init_radius=4.25 * voxel,
            init_sigma=2.0 * voxel,
            encoder_channels=(128, 256, 512, 1024, 2048),
            transformer_input_dim=2048,
            hidden_dim=128,
            sigma_d=4.8,
        ),
        loss=LossConfig(circle_log_scale=40.0),
        # the paper's 5e-2 is not used: with Adam every weight moves ~lr per step, and a short check on the
        # synthetic streets threw the overlap head far off (docs/interpretation.md, KITTI); the reference's 1e-4
        train=TrainConfig(learning_rate=1e-4, lr_decay_epochs=4, epochs=150),
        eval=EvalConfig(ransac_distance=0.3, ransac_n=4, samples=(5000,), lgr_acceptance_radius=0.6,
                        lgr_seed_spacing=1.2),
    )


def at_voxel(base: Config, v: float, *, radius: float, matching: float, ransac: float, overlap: float = 1.5,
             lgr: float | None = None) -> Config:
    """``base`` with every length derived from the input voxel ``v`` (the one place a preset's arithmetic lives):
    KPConv radius ``radius * v`` and sigma ``2 v`` (x 2^i per level, as the reference), matching radius
    ``matching * v``, overlap radius ``overlap * v``, the geometric embedding's distance scale sigma_d in
    proportion to the voxel (``base`` sigma_d x v / ``base`` voxel), RANSAC's inlier distance ``ransac * v`` and,
    when given, LGR's acceptance radius ``lgr * v`` (and its seed spacing, 2 x that)."""
    ev = base.eval.replace(ransac_distance=ransac * v)
    return base.replace(
        data=base.data.replace(voxel_size=v, matching_radius=matching * v, overlap_radius=overlap * v),
        model=base.model.replace(init_radius=radius * v, init_sigma=2.0 * v,
                                 sigma_d=base.model.sigma_d * v / base.data.voxel_size),
        eval=ev if lgr is None else ev.replace(lgr_acceptance_radius=lgr * v, lgr_seed_spacing=2 * lgr * v))


#: KPConv's first radius in input voxels: the reference's 3DMatch (2.5) and KITTI (4.25) backbones
INDOOR_RADIUS, OUTDOOR_RADIUS = 2.5, 4.25


def _cpu_demo() -> Config:
    """A reduced 3DMatch-like model for a 10-20 minute CPU run.

    Same structure as ``3dmatch`` (4 stages, KPConv + geometric transformer + both optimizers), but a 5 cm
    input voxel on at most 5000 points per cloud (~100 superpoints instead of ~400) and about 1/4 of the
    channels. All radii scale with the voxel as in the reference (r = 2.5 v 2^i, sigma = 2 v 2^i).
    """
    v = 0.05
    base = at_voxel(_3dmatch(), v, radius=INDOOR_RADIUS, matching=2, ransac=2)
    return base.replace(
        name="cpu_demo",
        # one compiled shape; no rotation augmentation: 300 steps cannot learn rotation invariance (the fragments
        # keep their camera frames, as the test pairs; docs/interpretation.md, "cpu_demo preset")
        data=base.data.replace(point_limit=5000, patch_k=128, max_correspondences=2048, ladder_classes=1,
                               augment_rotation=False),
        model=base.model.replace(
            init_dim=32,
            group_norm=8,
            encoder_channels=(64, 128, 256, 256),
            transformer_input_dim=256,
            hidden_dim=128,
            output_dim=128,
            blocks=("self", "cross", "self", "cross"),
        ),
        fgmo=base.fgmo.replace(subset_size=64, num_subsets=4),
        train=base.train.replace(epochs=2, train_pairs=150, val_pairs=16, checkpoint_every=50, learning_rate=3e-4),
    )


def _indoor_cpu() -> Config:
    """The long CPU schedule: ``cpu_demo``'s model trained for about 4 hours of this 2-core machine (one epoch of
    the synthetic world's 11 489 training pairs, in chunks that continue with ``--resume``).

    Every setting was chosen on the world's validation split (docs/training.md): the big world
    (``data.synthetic_world = "world"``: 150 varied rooms scanned along a hand-held path); rotation augmentation
    whose range rises from 0 to the full 180 degrees over the first 6000 pairs (a curriculum: at the full range
    from the start the first 1000 steps left the validation precision at 0.08-0.11); L_mbm from the first
    step at the paper's weight; L_cpgm, which alone keeps the coarse level at chance, enters after the coarse
    metric has formed and at a tenth of the paper's weight; validation every 500 steps on 64 pairs as they are and
    turned (``train.val_rotated``).
    """
    base = _cpu_demo()
    return base.replace(
        name="indoor_cpu",
        data=base.data.replace(synthetic_world="world", augment_rotation=True, augment_rotation_deg=180.0,
                               augment_rotation_ramp=6000),
        loss=base.loss.replace(pgm_warmup_steps=2000, pgm_ramp_steps=2000, pgm_weight=0.1),
        train=base.train.replace(epochs=1, train_pairs=0, val_pairs=64, val_every=500, checkpoint_every=250,
                                 max_to_keep=2, val_rotated=True, best_metric="rot_coarse_precision"),
    )


def _test() -> Config:
    """Tiny model for unit tests: 3 stages, 8 cm input voxel, <= 1500 points per cloud, a few channels."""
    v = 0.08
    base = at_voxel(_3dmatch(), v, radius=INDOOR_RADIUS, matching=2, ransac=2, lgr=2)
    return base.replace(
        name="test",
        data=base.data.replace(num_stages=3, neighbor_limits=(16, 16, 16), point_limit=1500, patch_k=32,
                               max_correspondences=512,
                               # one tight class + the catch-all: tests compile the step once
                               budget_ladder=((1536, 1024, 384), (1536, 1536, 1536))),
        model=base.model.replace(
            num_stages=3,
            init_dim=8,
            group_norm=4,
            encoder_channels=(16, 32, 64),
            transformer_input_dim=64,
            hidden_dim=32,
            output_dim=32,
            num_heads=2,
            fine_dim=16,
            blocks=("self", "cross"),
        ),
        **_smoke_settings(base),
    )


def _smoke_settings(base: Config) -> dict:
    """The solver, schedule and evaluation settings of the smoke-test presets (``test``, ``kitti_tiny``): few
    solver steps, one epoch, one sample count, 1000 RANSAC iterations, small LGR sizes."""
    return dict(
        pgmo=base.pgmo.replace(num_outer=5),
        fgmo=base.fgmo.replace(subset_size=16, num_subsets=2, num_outer=5),
        train=base.train.replace(epochs=1, checkpoint_every=2),
        eval=base.eval.replace(samples=(250,), ransac_iterations=1000, lgr_num_coarse=64, lgr_candidates=512,
                               lgr_seeds=64, lgr_degree_sample=256, lgr_shortlist=256))


def _kitti_cpu() -> Config:
    """The KITTI structure (5 stages, KPConv + geometric transformer + both optimizers) at CPU size.

    Input voxel 0.6 m (twice KITTI's) on at most 6000 points per scan, about 1/4 of the channels, two attention
    block pairs; every length scales with the voxel (:func:`at_voxel`; matching radius one voxel, as kitti's).
    """
    v = 0.6
    base = at_voxel(_kitti(), v, radius=OUTDOOR_RADIUS, matching=1, ransac=0.5, lgr=2)
    return base.replace(
        name="kitti_cpu",
        data=base.data.replace(point_limit=6000, patch_k=128, max_correspondences=2048),
        model=base.model.replace(
            init_dim=32, group_norm=8, encoder_channels=(64, 128, 256, 256, 256), transformer_input_dim=256,
            hidden_dim=64, output_dim=128, blocks=("self", "cross", "self", "cross")),
        fgmo=base.fgmo.replace(subset_size=64, num_subsets=4),
        train=base.train.replace(epochs=4, lr_decay_epochs=1, checkpoint_every=100),
    )


def _kitti_tiny() -> Config:
    """A tiny 3-stage KITTI-like model for smoke tests (1.2 m voxel, <= 1500 points per scan)."""
    v = 1.2
    base = at_voxel(_kitti(), v, radius=OUTDOOR_RADIUS, matching=2, ransac=0.5, lgr=2)
    return base.replace(
        name="kitti_tiny",
        data=base.data.replace(num_stages=3, point_limit=1500, patch_k=32, max_correspondences=512,
                               budget_ratios=(1.0, 0.5, 0.22)),
        model=base.model.replace(
            num_stages=3, init_dim=8, group_norm=4, encoder_channels=(16, 32, 64), transformer_input_dim=64,
            hidden_dim=32, output_dim=32, num_heads=2, fine_dim=16, blocks=("self", "cross")),
        **_smoke_settings(base),
    )


#: The reference implementation's fine level: its decoder stops at the second level (two upsampling layers),
#: 256 channels, GT patches of 64 (3DMatch) / 128 (KITTI) points there.
REFERENCE_FINE_LEVEL = 1
REFERENCE_FINE_DIM = 256


def _reference_layout(base: Config, name: str, topk: int = 3, **data_changes) -> Config:
    """GeoTransformer's own network (the reference implementation's released model): the preset's backbone and
    transformer, the decoder from the backbone's coarse features to the second level (256 channels), no overlap
    heads, the reference's KPConv conventions. What ``experiments.import_geotransformer`` converts the released
    weights into; evaluated with the reference's estimator (``eval.lgr_grouping = "reference"``, its fine matching
    settings: ``topk`` 3 indoors, 2 on KITTI)."""
    fl = REFERENCE_FINE_LEVEL
    return base.replace(name=name, data=base.data.replace(fine_level=fl, **data_changes),
                        model=base.model.replace(layout="geotransformer", conventions="reference", fine_level=fl,
                                                 fine_dim=REFERENCE_FINE_DIM),
                        loss=base.loss.replace(use_overlap=False),
                        eval=base.eval.replace(lgr_grouping="reference", lgr_refinements=5, lgr_topk=topk))


PRESETS = {"3dmatch": _3dmatch, "kitti": _kitti, "cpu_demo": _cpu_demo, "indoor_cpu": _indoor_cpu, "test": _test,
           "kitti_cpu": _kitti_cpu, "kitti_tiny": _kitti_tiny,
           "geotransformer_3dmatch": lambda: _reference_layout(_3dmatch(), "geotransformer_3dmatch", patch_k=64),
           "geotransformer_kitti": lambda: _reference_layout(_kitti(), "geotransformer_kitti", topk=2,
                                                             patch_k=128, matching_radius=0.6)}


def get_config(name: str) -> Config:
    """Return the named preset; raises ValueError listing the valid names."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


def config_to_dict(cfg: Config) -> dict:
    """JSON-ready nested dict of a Config (tuples become lists)."""
    return dataclasses.asdict(cfg)


def config_differences(a: Config, b: Config) -> list[tuple[str, str, Any, Any]]:
    """``(section, field, a's value, b's value)`` for every field in which two configs differ."""
    out = []
    for sec in _SECTIONS:
        sa, sb = getattr(a, sec), getattr(b, sec)
        for f in dataclasses.fields(sa):
            va, vb = getattr(sa, f.name), getattr(sb, f.name)
            if va != vb:
                out.append((sec, f.name, va, vb))
    return out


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
            sub = _SECTIONS.get(name) if cls is Config else None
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


_SECTIONS = {
    "data": DataConfig,
    "model": ModelConfig,
    "pgmo": PGMOConfig,
    "fgmo": FGMOConfig,
    "loss": LossConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
}


# ----------------------------------------------------------------------------------------------------------
# Typed overrides ("section.field=value" from the command line) and validation
# ----------------------------------------------------------------------------------------------------------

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
    if section not in _SECTIONS:
        raise InputError(f"{what}: unknown section {section!r}; choose one of {list(_SECTIONS)}")
    sub = getattr(cfg, section)
    hints = _field_types(type(sub))
    if name not in hints:
        raise InputError(f"{what}: {section} has no field {name!r}; fields: {', '.join(hints)}")
    value = convert_value(raw, hints[name], what)
    return cfg.replace(**{section: sub.replace(**{name: value})})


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
