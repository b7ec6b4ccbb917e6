"""Config: presets, their rules, (de)serialisation and the loading of configs written by earlier versions."""

import dataclasses

import pytest

from gmonet_jax.config import PRESETS, check_config, config_from_dict, config_to_dict, get_config


def test_presets_are_hashable_and_replaceable():
    for name in PRESETS:
        cfg = get_config(name)
        hash(cfg)  # usable as a jit static argument
        assert cfg.replace(name="x").name == "x"
        assert dataclasses.is_dataclass(cfg.model)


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


def test_old_configs_load_with_their_inert_circle_radii_dropped():
    """Configs written before the circle radius sets were read carried Predator's point-level radii, which
    nothing read; loading them must not switch the radius sets on. A new config round-trips them."""
    old = config_to_dict(get_config("3dmatch"))
    del old["loss"]["circle_anchors"]
    old["loss"]["circle_pos_radius"], old["loss"]["circle_neg_radius"] = 0.0375, 0.1
    cfg = config_from_dict(old)
    assert cfg.loss.circle_pos_radius is None and cfg.loss.circle_neg_radius is None
    new = get_config("3dmatch")
    new = new.replace(loss=new.loss.replace(circle_pos_radius=0.5, circle_neg_radius=1.0, circle_anchors=64))
    assert config_from_dict(config_to_dict(new)) == new


def test_configs_with_one_graph_matching_schedule_load_per_term():
    """Runs made while one schedule (loss.gm_warmup_steps / gm_ramp_steps / gm_weight) served both graph-matching
    terms load with it copied to each term's own fields."""
    old = config_to_dict(get_config("cpu_demo"))
    for term in ("pgm", "mbm"):
        for k in ("warmup_steps", "ramp_steps", "weight"):
            del old["loss"][f"{term}_{k}"]
    old["loss"].update(gm_warmup_steps=150, gm_ramp_steps=0, gm_weight=0.1)
    loss = config_from_dict(old).loss
    assert (loss.pgm_warmup_steps, loss.mbm_warmup_steps, loss.pgm_weight, loss.mbm_weight) == (150, 150, 0.1, 0.1)


def test_unknown_preset_names_choices():
    with pytest.raises(ValueError, match="cpu_demo"):
        get_config("nope")
