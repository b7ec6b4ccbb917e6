"""Shipped weights are loaded by name (gmonet_jax.pretrained): the API, the commands and the checkpoint loader."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from gmonet_jax import checkpoint, pretrained
from gmonet_jax.config import get_config
from gmonet_jax.errors import InputError
from gmonet_jax.model import gmonet

SHIPPED_DIR = Path(pretrained.__file__).parent


@pytest.fixture
def fake_shipped(tmp_path, monkeypatch):
    """A 'indoor' model in a temporary shipped folder: the untrained test preset."""
    cfg = get_config("test")
    checkpoint.export_numpy(gmonet.init_params(jax.random.PRNGKey(0), cfg.model), cfg, tmp_path / "indoor.npz")
    monkeypatch.setattr(pretrained, "_HERE", tmp_path)
    return tmp_path / "indoor.npz", cfg


def test_a_name_resolves_to_the_shipped_file(fake_shipped):
    path, cfg = fake_shipped
    assert pretrained.resolve_checkpoint("indoor") == path
    params, loaded = checkpoint.load_params("indoor")
    assert loaded == cfg
    ref, _ = checkpoint.load_numpy(path)
    flat, flat_ref = checkpoint.flatten_params(params), checkpoint.flatten_params(ref)
    assert all(np.array_equal(flat[k], flat_ref[k]) for k in flat_ref)


def test_an_existing_path_wins_over_a_name(tmp_path, monkeypatch, fake_shipped):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "indoor").mkdir()
    assert pretrained.resolve_checkpoint("indoor") == "indoor"
    assert pretrained.resolve_checkpoint(tmp_path / "x.npz") == tmp_path / "x.npz"


def test_unknown_or_missing_names_are_clear(tmp_path, monkeypatch):
    with pytest.raises(InputError, match="no shipped model named 'outdoorz'; shipped: indoor"):
        pretrained.shipped_path("outdoorz")
    monkeypatch.setattr(pretrained, "_HERE", tmp_path)
    with pytest.raises(InputError, match="shipped model 'indoor': .* is missing from this installation"):
        checkpoint.load_params("indoor")


def test_the_commands_take_a_shipped_name(fake_shipped, tmp_path, capsys):
    from experiments import register
    from tests.registration.conftest import make_pair

    src, ref, _ = make_pair(0, n=2000)
    np.save(tmp_path / "s.npy", src)
    np.save(tmp_path / "r.npy", ref)
    try:
        register.main([str(tmp_path / "s.npy"), str(tmp_path / "r.npy"), "--checkpoint", "indoor"])
    except SystemExit as e:  # an untrained network may fail to register: exit 3, never "no such file"
        assert e.code == register.EXIT_FAILED
    assert "GMONet checkpoint indoor" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        register.main([str(tmp_path / "s.npy"), str(tmp_path / "r.npy"), "--checkpoint", "nowhere"])
    assert e.value.code == 2


@pytest.mark.skipif(not (SHIPPED_DIR / "indoor.npz").is_file(), reason="no shipped indoor model in this checkout")
def test_the_shipped_file_matches_its_config():
    params, cfg = checkpoint.load_params("indoor")
    expected = checkpoint.param_shapes(gmonet.init_params(jax.random.PRNGKey(0), cfg.model))
    assert checkpoint.param_shapes(params) == expected
    assert (SHIPPED_DIR / "indoor.npz").stat().st_size < 25 * 2**20


@pytest.mark.skipif(not (SHIPPED_DIR / "indoor.npz").is_file(), reason="no shipped indoor model in this checkout")
def test_the_shipped_model_registers_the_real_pair_0_1(real_3dmatch):
    """The shipped weights by name on the real redkitchen pair 0-1 (LGR): within 5 deg and 10 cm of the truth, as
    it is and with its source turned by a random rotation (the 24-turn rotation search)."""
    import gmonet_jax
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.data.sources import RotatedSource
    from gmonet_jax.geometry import relative_rotation_error

    pair = np.load(real_3dmatch / "7-scenes-redkitchen__0__1.npz")
    sample = PairSample(pair["src"], pair["ref"], pair["transform"], {})
    turned = RotatedSource([sample], seed=0)[0]
    for s, search in ((sample, 1), (turned, 24)):
        res = gmonet_jax.register(s.src.astype(np.float64), s.ref.astype(np.float64), checkpoint="indoor",
                                  estimator="lgr", rotation_search=search)
        assert res.found, res.failure
        assert relative_rotation_error(res.transformation[:3, :3], s.transform[:3, :3]) < 5.0
        assert np.linalg.norm(res.transformation[:3, 3] - s.transform[:3, 3]) < 0.10
