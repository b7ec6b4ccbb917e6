"""check_config / validate_config: the fields' own rules, then the rules across fields, in the words users see."""

import dataclasses

import pytest

from gmonet_jax.config import FIELD_RULES, SECTIONS, check_config, get_config, validate_config
from gmonet_jax.config.rules import rules_of
from gmonet_jax.errors import InputError


def test_field_rules_are_the_fields_own_declarations():
    assert FIELD_RULES == {(sec, name): c for sec, cls in SECTIONS.items() for name, c in rules_of(cls).items()}
    assert len(FIELD_RULES) == 144  # the table they replaced, + model.embed_share_mib, eval.rotation_search


@pytest.mark.parametrize("sec,name,value,line", [
    ("train", "batch_size", 0, "train.batch_size = 0: must be >= 1"),
    ("data", "voxel_size", -0.1, "data.voxel_size = -0.1: must be > 0"),
    ("data", "augment_scale", (1.2, 0.8), "data.augment_scale = (1.2, 0.8): must be None or 0 < low <= high"),
    ("model", "blocks", ("self", "x"), "model.blocks = ('self', 'x'): must be a non-empty list of 'self' / 'cross'"),
    ("fgmo", "polytope", "half", "fgmo.polytope = 'half': must be one of ['full', 'sub']"),
    ("eval", "ransac_n", 2, "eval.ransac_n = 2: must be >= 3"),
    ("train", "adam_b2", 1.0, "train.adam_b2 = 1.0: must be in [0, 1)"),
    ("loss", "circle_pos_radius", 0.0, "loss.circle_pos_radius = 0.0: must be None or > 0"),
    ("train", "best_metric", " ", "train.best_metric = ' ': must name a validation key"),
    ("data", "budget_steps", "x", "data.budget_steps = 'x': every entry must be > 0"),  # a TypeError: refused
])
def test_a_bad_field_gives_its_line(sec, name, value, line):
    cfg = get_config("test")
    cfg = cfg.replace(**{sec: dataclasses.replace(getattr(cfg, sec), **{name: value})})
    assert check_config(cfg) == [line]


def test_rules_across_fields_come_after_the_fields_own():
    cfg = get_config("test")
    bad = cfg.replace(model=cfg.model.replace(num_stages=4, hidden_dim=33), train=cfg.train.replace(epochs=0),
                      data=cfg.data.replace(voxel_size=0.0))
    assert check_config(bad) == [
        "data.voxel_size = 0.0: must be > 0",
        "train.epochs = 0: must be >= 1",
        "model.num_stages = 4 and data.num_stages = 3 must be equal",
        "model.encoder_channels has 3 entries, model.num_stages is 4",
        "model.hidden_dim = 33 must be divisible by model.num_heads = 2",
    ]


def test_validate_config_lists_every_problem_in_one_error():
    cfg = get_config("test")
    assert validate_config(cfg) is cfg
    bad = cfg.replace(model=cfg.model.replace(layout="geotransformer"), loss=cfg.loss.replace(lambda_c=-1.0))
    with pytest.raises(InputError) as e:
        validate_config(bad, "run/config.json")
    assert str(e.value) == ("run/config.json: invalid configuration: loss.lambda_c = -1.0: must be >= 0; "
                            "model.layout = 'geotransformer' has no overlap heads: set loss.use_overlap = false")


def test_the_fine_circle_radii_must_nest():
    cfg = get_config("test")
    bad = cfg.replace(loss=cfg.loss.replace(fine_circle_pos_radius=0.2, fine_circle_neg_radius=0.1))
    assert check_config(bad) == ["loss.fine_circle_neg_radius = 0.1 is below loss.fine_circle_pos_radius = 0.2 "
                                 "(negatives lie beyond the positives' radius)"]
