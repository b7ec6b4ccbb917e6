import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.solvers import _common, use_cpu_cores


def _scale(batch, config, inner):
    assert inner in ("map", "vmap")
    return {"y": batch["x"] * config, "n": jnp.sum(batch["x"], axis=1)}


def test_resolve_batch_method():
    assert jax.local_device_count() == 2  # conftest's host devices
    assert _common.resolve_batch_method("auto") == "split"
    assert _common.resolve_batch_method("auto", in_jit=True) == "map"  # CPU backend
    assert _common.resolve_batch_method("split", in_jit=True) == "map"
    assert _common.resolve_batch_method("vmap") == "vmap"
    with pytest.raises(ValueError, match="'method'.*'lax'"):
        _common.resolve_batch_method("lax")


@pytest.mark.parametrize("b", [1, 2, 3, 5])
def test_split_batch_pads_and_unpads(b):
    x = jnp.arange(b * 4, dtype=jnp.float32).reshape(b, 4)
    out = _common.split_batch(_scale, {"x": x}, 3.0, "map")
    np.testing.assert_array_equal(np.asarray(out["y"]), 3.0 * np.asarray(x))
    np.testing.assert_array_equal(np.asarray(out["n"]), np.asarray(x).sum(1))
    assert out["y"].shape == (b, 4) and len(out["y"].devices()) == 1


def test_split_program_spans_every_local_device():
    _, sharding = _common._split_program(_scale, 2.0, "map", tuple(jax.local_devices()))
    assert sharding.mesh.devices.size == jax.local_device_count() == 2


def test_use_cpu_cores_after_start_keeps_the_running_count():
    jax.numpy.zeros(1).block_until_ready()  # JAX has started
    assert use_cpu_cores(4) == 2
    with pytest.raises(ValueError, match="num_devices"):
        use_cpu_cores(-1)
