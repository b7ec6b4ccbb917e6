"""registration.device.register_lgr: the grouping named by the config gets the config whole."""

import pytest

from gmonet_jax.registration import device
from gmonet_jax.registration.lgr.config import GROUPINGS
from tests.registration.conftest import lgr_config


def test_register_lgr_hands_the_config_whole_to_its_grouping(monkeypatch):
    calls = []
    for name in ("register_consistency", "register_patches", "register_reference"):
        monkeypatch.setattr(device, name, lambda *a, name=name: calls.append((name, a)) or name)
    outputs, patches, lengths = object(), object(), object()
    configs = {g: lgr_config(grouping=g) for g in GROUPINGS}
    got = [device.register_lgr(outputs, patches, lengths, 1, configs[g]) for g in GROUPINGS]
    assert got == ["register_consistency", "register_patches", "register_reference"]
    assert calls == [("register_consistency", (outputs, configs["consistency"])),
                     ("register_patches", (outputs, patches, lengths, 1, configs["patches"])),
                     ("register_reference", (outputs, patches, lengths, 1, configs["reference"]))]
    with pytest.raises(ValueError, match="eval.lgr_grouping must be 'consistency', 'patches' or 'reference'"):
        device.register_lgr(outputs, patches, lengths, 1, lgr_config(grouping="nearest"))
