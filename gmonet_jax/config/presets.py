"""The named presets (``get_config``) and ``at_voxel``, the one place a preset's length arithmetic lives.

* ``3dmatch``  - the paper / GeoTransformer settings for 3DMatch (4 stages, 0.025 m voxel).
* ``kitti``    - the outdoor settings (5 stages, 0.3 m voxel).
* ``cpu_demo`` - a reduced 3DMatch-like model that trains in minutes on a laptop CPU.
* ``indoor_cpu`` - ``cpu_demo``'s model on the long CPU schedule (the synthetic world, docs/training.md).
* ``test`` / ``kitti_tiny`` - tiny models for unit and smoke tests; ``kitti_cpu`` - KITTI's structure at CPU size.
* ``geotransformer_3dmatch`` / ``geotransformer_kitti`` - the reference implementation's own network
  (``ModelConfig.layout = "geotransformer"``: no overlap heads, decoder from the backbone's coarse features), the
  layout GeoTransformer's released weights import into.

The numbers come from ``shared/docs/reference-notes.md`` section 1 (reference implementations) and the
GMONet paper Sec. IV-A; deviations are documented in ``docs/interpretation.md``.
"""

from __future__ import annotations

from gmonet_jax.config.sections import Config, DataConfig, EvalConfig, LossConfig, ModelConfig, TrainConfig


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
        # keep their camera frames, as the test pairs; docs/interpretation.md, "cpu_demo preset"); the demo world:
        # on the original generator's box rooms the coarse level stays near chance for 300 steps (docs/training.md)
        data=base.data.replace(point_limit=5000, patch_k=128, max_correspondences=2048, ladder_classes=1,
                               augment_rotation=False, synthetic_world="demo"),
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
        # L_cpgm (PGMO's transported mass, the coarse term) waits for the coarse level to form: at full weight from
        # step 0 it keeps coarse matching at chance, and even at 0.1 from step 200 it pulled the validation precision
        # from 0.23 to 0.16 in 50 steps, so within the demo's 300 steps it stays off (its solver skipped); a longer
        # run (--epochs) ramps it to 0.1 over the next 100 (docs/training.md, "The main command's schedule")
        loss=base.loss.replace(pgm_warmup_steps=300, pgm_ramp_steps=100, pgm_weight=0.1),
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
