"""Checkpoint save/restore, best-by-validation, numpy export round trip, and clear errors."""

import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax import checkpoint
from gmonet_jax.config import config_to_dict, get_config


def _params():
    return {"encoder": {"conv_0": {"kernel": np.arange(6.0, dtype=np.float32).reshape(2, 3), "bias": np.ones(3)}},
            "head": {"w": np.full((4,), 2.0, np.float32)}}


def test_export_numpy_round_trip(tmp_path):
    cfg = get_config("test").replace(name="exported")
    path = checkpoint.export_numpy(_params(), cfg, tmp_path / "p.npz")
    params, cfg2 = checkpoint.load_numpy(path)
    assert cfg2 == cfg
    np.testing.assert_array_equal(params["encoder"]["conv_0"]["kernel"], _params()["encoder"]["conv_0"]["kernel"])
    assert set(checkpoint.flatten_params(params)) == {"encoder/conv_0/kernel", "encoder/conv_0/bias", "head/w"}
    # No temporary files are left next to the export.
    assert [p.name for p in tmp_path.iterdir()] == ["p.npz"]


def test_load_numpy_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        checkpoint.load_numpy(tmp_path / "missing.npz")
    np.savez(tmp_path / "plain.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="no embedded config"):
        checkpoint.load_numpy(tmp_path / "plain.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        checkpoint.load_numpy(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match=".npz"):
        checkpoint.export_numpy(_params(), get_config("test"), tmp_path / "x.txt")


def test_checkpointer_latest_and_best(tmp_path):
    cfg = get_config("test")
    ck = checkpoint.Checkpointer(tmp_path, max_to_keep=2, best_mode="max")
    state = {"step": jnp.array(0), "params": {"w": jnp.zeros(3)}}
    for step, score in [(1, 0.2), (2, 0.9), (3, 0.5)]:
        s = {"step": jnp.array(step), "params": {"w": jnp.full(3, float(step))}}
        meta = {"config": config_to_dict(cfg), "epoch": step}
        ck.save(step, s, meta)
        ck.save_best(step, s, meta, score)
    ck.wait()
    assert ck.latest.all_steps() == [2, 3]
    restored, meta = ck.restore_latest(state)
    assert int(restored["step"]) == 3 and meta["epoch"] == 3
    ck.close()
    params, cfg2, meta2 = checkpoint.load_checkpoint_params(tmp_path)  # prefers best
    np.testing.assert_array_equal(params["w"], np.full(3, 2.0))
    assert cfg2 == cfg and meta2["epoch"] == 2


def test_load_checkpoint_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="no orbax checkpoint"):
        checkpoint.load_checkpoint_params(tmp_path)
