"""gmonet_jax.train.step: the NaN guard, the graph-matching warm-up step, the optimizer's update rule."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gmonet_jax import train
from gmonet_jax.config import get_config
from tests.train.helpers import batch_of_two_config, two_pair_batch


def test_nan_guard_skips_update(tiny_synthetic_root):
    cfg = batch_of_two_config()
    singles, batch = two_pair_batch(tiny_synthetic_root, cfg)
    tx = train.make_optimizer(cfg.train, 10)
    state = train.init_state(cfg, singles[0], tx)
    before = jax.tree.map(np.asarray, state.params)
    # A corrupt label that slipped past the host checks (the network itself ignores a NaN coordinate: its
    # neighbourhoods are built from index validity and distance tests, which NaN fails).
    bad = batch._replace(fine_overlap=batch.fine_overlap.copy())
    bad.fine_overlap[0, 0, 0] = np.nan
    mesh = train.data_mesh(2, devices=jax.devices()[:1])
    state, (_, extra) = train.train_step(train.replicate(state, mesh), train.shard_batch(bad, mesh), cfg, 10)
    assert not bool(extra["finite"])
    assert int(state.bad_steps) == 1 and int(state.step) == 1
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))


def test_gm_warmup_step_is_the_baseline_step_then_the_full_one(tiny_synthetic_root):
    """During the terms' warm-up (loss.pgm_warmup_steps, mbm_warmup_steps) the step skips the solvers and equals
    the circle + overlap baseline's; at the first step after it the graph-matching terms are back with their
    full weight."""
    cfg = batch_of_two_config()
    cfg = cfg.replace(loss=cfg.loss.replace(pgm_warmup_steps=1, mbm_warmup_steps=1))
    base = cfg.replace(loss=cfg.loss.replace(use_pgm=False, use_mbm=False))
    singles, batch = two_pair_batch(tiny_synthetic_root, cfg)
    tx = train.make_optimizer(cfg.train, 10)
    mesh = train.data_mesh(2, devices=jax.devices()[:1])
    start = train.init_state(cfg, singles[0], tx)
    sharded = train.shard_batch(batch, mesh)
    run = lambda c, st: train.train_step(train.replicate(jax.tree.map(jnp.copy, st), mesh), sharded, c, 10)
    warm, (m_warm, _) = run(cfg, start)
    plain, (m_plain, _) = run(base, start)
    assert float(jnp.max(m_warm.pgm)) == 0.0 and float(jnp.max(m_warm.mbm)) == 0.0
    np.testing.assert_allclose(np.asarray(m_warm.loss), np.asarray(m_plain.loss), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(warm.params), jax.tree.leaves(plain.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    _, (m_after, _) = run(cfg, warm)
    assert float(jnp.min(m_after.pgm)) > 0.0 and float(jnp.min(m_after.mbm)) > 0.0
    total = m_after.circle + m_after.pgm + m_after.mbm + m_after.overlap
    np.testing.assert_allclose(np.asarray(m_after.loss), np.asarray(total), rtol=1e-5)


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_optimizer_matches_pytorch_update_rule(optimizer):
    """Three steps on a toy quadratic against the update rule of torch.optim.SGD(momentum, weight_decay) /
    torch.optim.Adam(betas, weight_decay) written out by hand (clipping off, constant learning rate)."""
    tc = get_config("test").train.replace(optimizer=optimizer, learning_rate=0.1, weight_decay=0.01, grad_clip=0.0,
                                          momentum=0.9, adam_b1=0.8, adam_b2=0.99, lr_decay=1.0)
    tx = train.make_optimizer(tc, 10)
    target = np.array([1.0, -2.0, 0.5])
    grad_fn = jax.grad(lambda p: 0.5 * jnp.sum((p["w"] - target) ** 2))
    p = {"w": jnp.zeros(3)}
    state = tx.init(p)
    w, buf, m, v = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    for t in range(1, 4):
        upd, state = tx.update(grad_fn(p), state, p)
        p = optax.apply_updates(p, upd)
        g = (w - target) + tc.weight_decay * w  # L2 decay added to the gradient, as PyTorch
        if optimizer == "sgd":
            buf = tc.momentum * buf + g
            w = w - tc.learning_rate * buf
        else:
            m = tc.adam_b1 * m + (1 - tc.adam_b1) * g
            v = tc.adam_b2 * v + (1 - tc.adam_b2) * g * g
            w = w - tc.learning_rate * (m / (1 - tc.adam_b1**t)) / (np.sqrt(v / (1 - tc.adam_b2**t)) + 1e-8)
        np.testing.assert_allclose(np.asarray(p["w"]), w, rtol=1e-5, atol=1e-6)


def test_at_step_places_the_schedule_and_leaves_the_moments():
    """``at_step``: the learning rate of the next update is the schedule's at that step (here two decays of 0.5
    in), and Adam's first update after it is still a first update (its bias correction restarts with the
    moments): exactly lr(step) * sign(g) on a toy quadratic; the train step's counter is the step."""
    tc = get_config("test").train.replace(optimizer="adam", learning_rate=0.1, weight_decay=0.0, grad_clip=0.0,
                                          lr_decay=0.5, lr_decay_epochs=1)
    tx = train.make_optimizer(tc, 2)  # two steps an epoch: step 4 is two decays in
    p = {"w": jnp.zeros(3)}
    g = {"w": jnp.array([1.0, -2.0, 0.5])}
    state = train.TrainState(step=jnp.zeros((), jnp.int32), params=p, opt_state=tx.init(p),
                             rng=jax.random.PRNGKey(0), bad_steps=jnp.zeros((), jnp.int32))
    placed = train.at_step(state, 4)
    assert int(placed.step) == 4
    fresh, _ = tx.update(g, state.opt_state, p)
    upd, _ = tx.update(g, placed.opt_state, p)
    np.testing.assert_allclose(np.asarray(fresh["w"]), -0.1 * np.sign(g["w"]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(upd["w"]), -0.025 * np.sign(g["w"]), rtol=1e-5)
