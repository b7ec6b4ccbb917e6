"""Presets: every one valid, hashable and replaceable, with the documented solver temperature and decoder layout."""

import dataclasses

import pytest

from gmonet_jax.config import INDOOR_RADIUS, PRESETS, at_voxel, check_config, config_differences, get_config


def test_presets_are_hashable_and_replaceable():
    for name in PRESETS:
        cfg = get_config(name)
        hash(cfg)  # usable as a jit static argument
        assert cfg.replace(name="x").name == "x"
        assert dataclasses.is_dataclass(cfg.model)


def test_every_preset_is_valid_and_named_after_itself():
    for name in PRESETS:
        cfg = get_config(name)
        assert check_config(cfg) == [], name
        assert cfg.name == name


def test_every_training_preset_uses_the_training_solver_temperature():
    """All presets train PGMO / FGMO at the documented temperature,
    not at the standalone solvers' accurate-but-sharp defaults (docs/interpretation.md)."""
    from gmonet_jax.config import TRAIN_FGMO_EPSILON, TRAIN_PGMO_EPSILON, FGMOConfig, PGMOConfig

    for name, make in PRESETS.items():
        cfg = make()
        assert cfg.pgmo.epsilon == TRAIN_PGMO_EPSILON and cfg.fgmo.epsilon == TRAIN_FGMO_EPSILON, name
    assert PGMOConfig().epsilon != TRAIN_PGMO_EPSILON and FGMOConfig().epsilon != TRAIN_FGMO_EPSILON


def test_presets_follow_the_papers_decoder_and_the_reference_layout_its_own():
    """3dmatch / kitti / cpu_demo decode to the input points with 32 channels (paper Fig. 1); the
    geotransformer_* presets stop at the second level with 256, as the reference; data and model agree."""
    for name in ("3dmatch", "kitti", "cpu_demo"):
        cfg = get_config(name)
        assert (cfg.data.fine_level, cfg.model.fine_level, cfg.model.fine_dim) == (0, 0, 32), name
        assert check_config(cfg) == []
    for name, k, radius in (("geotransformer_3dmatch", 64, 0.05), ("geotransformer_kitti", 128, 0.6)):
        cfg = get_config(name)
        assert (cfg.data.fine_level, cfg.model.fine_level, cfg.model.fine_dim) == (1, 1, 256), name
        assert (cfg.data.patch_k, cfg.data.matching_radius) == (k, radius)
    assert get_config("kitti").data.matching_radius == 0.3  # the paper's 30 cm at its level 0


def test_at_voxel_reproduces_the_paper_preset_from_its_voxel():
    """The 3DMatch preset's lengths are at_voxel's arithmetic at 2.5 cm (up to float rounding)."""
    cfg = get_config("3dmatch")
    derived = at_voxel(cfg, cfg.data.voxel_size, radius=INDOOR_RADIUS, matching=2, ransac=2)
    for _sec, _name, a, b in config_differences(derived, cfg):
        assert a == pytest.approx(b, rel=1e-12)


def test_unknown_preset_names_choices():
    with pytest.raises(ValueError, match="cpu_demo"):
        get_config("nope")
