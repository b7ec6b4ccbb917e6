"""Config <-> dict: every preset round-trips through JSON, and configs written by earlier versions still load."""

import json

import pytest

from gmonet_jax.config import PRESETS, config_from_dict, config_to_dict, get_config


def test_every_preset_round_trips_through_json():
    for name in PRESETS:
        cfg = get_config(name)
        assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg, name


def test_unknown_fields_are_named():
    d = config_to_dict(get_config("test"))
    d["loss"]["bogus"] = 1
    with pytest.raises(ValueError, match=r"LossConfig: unknown config fields \['bogus'\]"):
        config_from_dict(d)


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
