"""The shared solver skeleton (solvers.core): scaling loop, schedule, repair, front end."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.config import FGMOConfig, PGMOConfig
from gmonet_jax.solvers import core, fgmo, pgmo
from gmonet_jax.solvers._common import NEG


def _kernel(b=None, n=6, m=5, seed=0):
    shape = (n, m) if b is None else (b, n, m)
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def test_log_scaling_reaches_the_marginals_and_respects_caps_and_mass():
    logk = _kernel()
    p = jnp.full((6,), 1 / 6, jnp.float32)
    q = jnp.full((5,), 1 / 5, jnp.float32)
    f, g, h = core.log_scaling(logk, 200, log_p=jnp.log(p), log_q=jnp.log(q))
    assert h is None
    plan = np.asarray(jnp.exp(logk + f[:, None] + g[None, :]))
    np.testing.assert_allclose(plan.sum(1), p, atol=1e-6)
    np.testing.assert_allclose(plan.sum(0), q, atol=1e-6)
    # cap 0 + a mass step: the partial polytope Gamma 1 <= p, Gamma^T 1 <= q, 1^T Gamma 1 = s
    f, g, h = core.log_scaling(logk, 500, log_p=jnp.log(p), log_q=jnp.log(q), cap=0.0, log_mass=jnp.log(0.5))
    assert float(jnp.max(f)) <= 0 and float(jnp.max(g)) <= 0
    plan = np.asarray(jnp.exp(logk + f[:, None] + g[None, :] + h))
    assert plan.sum(1).max() <= 1 / 6 + 1e-5 and plan.sum(0).max() <= 1 / 5 + 1e-5
    np.testing.assert_allclose(plan.sum(), 0.5, rtol=1e-4)


def test_log_scaling_masks_and_leading_batch_axes():
    logk = _kernel(b=3)
    row_valid = jnp.arange(6) < 4
    masked = jnp.where(row_valid[:, None], logk, NEG)
    f, g, _ = core.log_scaling(masked[0], 30, row_valid=row_valid, cap=0.0)
    assert np.all(np.asarray(f)[4:] == 0.0)
    # a leading axis is a batch axis: the same as vmap over it (lgr.log_optimal_transport relies on it)
    fb, gb, _ = core.log_scaling(logk, 20, log_p=jnp.zeros((3, 6)), log_q=jnp.zeros((3, 5)))
    fv, gv = jax.vmap(lambda k: core.log_scaling(k, 20, log_p=jnp.zeros(6), log_q=jnp.zeros(5))[:2])(logk)
    np.testing.assert_array_equal(np.asarray(fb), np.asarray(fv))
    np.testing.assert_array_equal(np.asarray(gb), np.asarray(gv))


def test_epsilon_schedule():
    const = np.asarray(core.epsilon_schedule(0.1, None, 4, jnp.float32))
    np.testing.assert_array_equal(const, np.full(4, 0.1, np.float32))
    np.testing.assert_array_equal(np.asarray(core.epsilon_schedule(0.1, 1.0, 1, jnp.float32)), np.float32([0.1]))
    sched = np.asarray(core.epsilon_schedule(0.01, 1.0, 5, jnp.float32))
    np.testing.assert_allclose(sched, [1.0, 10 ** -0.5, 0.1, 10 ** -1.5, 0.01], rtol=1e-6)


def test_scale_down_and_round_to_polytope():
    plan = jnp.exp(_kernel())
    p = jnp.full((6,), 0.1, jnp.float32)
    q = jnp.full((5,), 0.15, jnp.float32)
    down = np.asarray(core.scale_down(plan, p, q))
    assert down.sum(1).max() <= 0.1 * (1 + 1e-6) and down.sum(0).max() <= 0.15 * (1 + 1e-6)
    assert np.all(down <= np.asarray(plan))
    rounded = np.asarray(core.round_to_polytope(plan * 1e-3, p, q, jnp.float32(0.5)))
    assert rounded.min() >= 0 and rounded.sum(1).max() <= 0.1 + 1e-6 and rounded.sum(0).max() <= 0.15 + 1e-6
    np.testing.assert_allclose(rounded.sum(), 0.5, rtol=1e-5)
    g = jax.grad(lambda x: jnp.sum(core.round_to_polytope(x, p, q, jnp.float32(0.5)) ** 2))(plan.at[0].set(1e-40))
    assert np.all(np.isfinite(np.asarray(g)))


def test_front_end_checks_before_jit_and_names_the_solver():
    prob = fgmo.fgmo_problem(jnp.ones((3, 3)), jnp.zeros((3, 3)), jnp.zeros((3, 3)))
    with pytest.raises(TypeError, match="'config' must be a FGMOConfig, got PGMOConfig"):
        fgmo.solve(prob, PGMOConfig())
    with pytest.raises(TypeError, match="'config' must be a PGMOConfig"):
        pgmo.solve_batch(jax.tree.map(lambda a: a[None], prob), FGMOConfig())
    traces = []
    front = core.make_front_end(lambda pr, config: traces.append(1) or pr.cost_pq * 2, fgmo._validate, FGMOConfig)
    with pytest.raises(ValueError, match="cost_q"):
        front.solve(prob._replace(cost_q=jnp.zeros((2, 2))))
    assert not traces  # the check ran before anything was traced
    np.testing.assert_array_equal(np.asarray(front.solve(prob)), 2 * np.ones((3, 3)))
    stacked = jax.tree.map(lambda *a: jnp.stack(a), prob, prob, prob)
    for method in ("vmap", "map", "split"):
        np.testing.assert_array_equal(np.asarray(front.solve_batch(stacked, method=method)), 2 * np.ones((3, 3, 3)))
    assert pgmo.solve.__module__ == "gmonet_jax.solvers.pgmo" and pgmo.solve.__name__ == "solve"
    assert ":func:`fgmo_solve`" in fgmo.solve_batch.__doc__
