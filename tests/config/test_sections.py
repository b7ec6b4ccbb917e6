"""The section dataclasses: each field declares its rule beside itself; SECTIONS is Config's sections."""

import dataclasses

from gmonet_jax.config import SECTIONS, Config, config_differences, get_config
from gmonet_jax.config.rules import Check, check_of


def test_every_field_of_every_section_declares_its_rule():
    """``name: type = rule(default, check)`` for every field, ANY_VALUE where none applies: a field added with a
    plain default (and so no validation) fails here."""
    missing = [f"{sec}.{f.name}" for sec, cls in SECTIONS.items() for f in dataclasses.fields(cls)
               if not isinstance(check_of(f), Check)]
    assert missing == []


def test_sections_are_configs_sections_in_order():
    assert list(SECTIONS) == [f.name for f in dataclasses.fields(Config) if f.name != "name"]
    cfg = Config()
    assert all(type(getattr(cfg, sec)) is cls for sec, cls in SECTIONS.items())


def test_config_differences_lists_changed_fields():
    a = get_config("test")
    b = a.replace(train=a.train.replace(epochs=7), eval=a.eval.replace(samples=(10,)))
    assert config_differences(a, b) == [("train", "epochs", 1, 7), ("eval", "samples", (250,), (10,))]
    assert config_differences(a, a) == []
