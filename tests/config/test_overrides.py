"""--set section.field=value: the text of any field's value sets that value back."""

import pytest

from gmonet_jax.config import PRESETS, SECTIONS, apply_override, check_config, get_config
from gmonet_jax.errors import InputError


def test_every_field_of_every_preset_can_be_set_to_its_own_value():
    """repr of each value, read back through the field's declared type, gives the same config: every field but
    model.kernel_points (imported, never typed on a command line) can be set with --set."""
    for name in PRESETS:
        cfg = get_config(name)
        for sec, cls in SECTIONS.items():
            for field in cls.__dataclass_fields__:
                item = f"{sec}.{field}={getattr(getattr(cfg, sec), field)!r}"
                if (sec, field) == ("model", "kernel_points"):
                    with pytest.raises(InputError, match="cannot be set from the command line"):
                        apply_override(cfg, item)
                    continue
                assert apply_override(cfg, item) == cfg, (name, item)


def test_set_leaves_the_rules_to_validation():
    """--set parses types only: a well-typed value that a field's rule refuses is check_config's to report."""
    cfg = apply_override(get_config("test"), "train.batch_size=0")
    assert cfg.train.batch_size == 0
    assert check_config(cfg) == ["train.batch_size = 0: must be >= 1"]
