"""gmonet_jax.train.sharding: a step on a two-device data mesh equals the step on one device."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax import train
from tests.train.helpers import batch_of_two_config, two_pair_batch


def test_data_parallel_step_equals_single_device(tiny_synthetic_root):
    if jax.device_count() < 2:
        pytest.skip("needs XLA_FLAGS=--xla_force_host_platform_device_count=2 (set by conftest)")
    cfg = batch_of_two_config()
    singles, batch = two_pair_batch(tiny_synthetic_root, cfg)
    tx = train.make_optimizer(cfg.train, 10)
    state0 = train.init_state(cfg, singles[0], tx)
    mesh1 = train.data_mesh(2, devices=jax.devices()[:1])
    mesh2 = train.data_mesh(2)
    assert mesh2.devices.size == 2
    s1, (m1, _) = train.train_step(train.replicate(jax.tree.map(jnp.copy, state0), mesh1),
                                   train.shard_batch(batch, mesh1), cfg, 10)
    s2, (m2, _) = train.train_step(train.replicate(jax.tree.map(jnp.copy, state0), mesh2),
                                   train.shard_batch(batch, mesh2), cfg, 10)
    # Same math, different XLA programs (partitioned vs not): float32 reduction order differs and the iterative
    # solvers amplify it a little, so compare to 1e-3 relative rather than bitwise.
    np.testing.assert_allclose(np.asarray(m1.loss), np.asarray(m2.loss), rtol=1e-3)
    assert s2.params["encoder"] is not None
    d1 = jax.tree.leaves(jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), s1.params, state0.params))
    d2 = jax.tree.leaves(jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), s2.params, state0.params))
    # The updates (not the params, which are dominated by their initial values) must agree.
    num = sum(float(np.sum((a - b) ** 2)) for a, b in zip(d1, d2, strict=True))
    den = sum(float(np.sum(a**2)) for a in d1)
    assert den > 0 and num / den < 1e-2, (num, den)
    # and the sharded step really ran on both devices
    assert len(jax.tree.leaves(s2.params)[0].sharding.device_set) == 2
