import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.config import FGMOConfig
from gmonet_jax.solvers import costs, fgmo
from gmonet_jax.solvers.costs import Side
from tests.solvers.helpers import noisy_copy, recovered

CFG = FGMOConfig()


def copy_problem(m=128, feat_noise=1.0, alpha=0.01, seed=0, dtype=np.float32):
    x, f, y, g, match = noisy_copy(m, feat_noise=feat_noise, dim=32, seed=seed)
    a = lambda v: jnp.asarray(v, dtype)
    prob = fgmo.fgmo_problem(costs.inter_affinity(a(f), a(g)), costs.intra_affinity(a(f), a(x), alpha),
                             costs.intra_affinity(a(g), a(y), alpha))
    return prob, match


def test_recovers_noisy_permuted_copy():
    prob, match = copy_problem(m=128, feat_noise=1.0)
    out = fgmo.solve(prob, CFG)
    assert recovered(out.plan, match) >= 0.95
    assert float(out.marginal_error) < 1e-2
    # doubly stochastic: every row and column sums to 1
    np.testing.assert_allclose(np.asarray(out.plan.sum(0)), 1.0, atol=1e-5)


def test_graph_term_beats_linear_assignment_when_features_are_noisy():
    # Strong feature noise: the nearest-feature assignment is poor, the intra-graph geometry repairs it.
    prob, match = copy_problem(m=64, feat_noise=1.5, alpha=0.5, seed=1)
    nn = float(np.mean(np.asarray(prob.cost_pq).argmin(0) == match))
    out = fgmo.solve(prob, CFG)
    assert recovered(out.plan, match) >= nn + 0.1


def test_vmap_and_map_equal_loop():
    probs = [copy_problem(m=16, seed=s)[0] for s in range(3)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *probs)
    loop = [fgmo.solve(p, CFG) for p in probs]
    for method in ("vmap", "map", "split"):
        out = fgmo.solve_batch(stacked, CFG, method=method)
        assert out.plan.shape[0] == 3 and len(out.plan.devices()) == 1
        for i, ref in enumerate(loop):
            np.testing.assert_allclose(np.asarray(out.plan[i]), np.asarray(ref.plan), atol=1e-5)


def test_gradient_matches_central_differences():
    with jax.enable_x64(True):
        prob, _ = copy_problem(m=6, feat_noise=1.0, alpha=0.3, seed=2, dtype=np.float64)
        cfg = CFG.replace(num_outer=6, epsilon=0.5)
        w = jnp.asarray(np.random.default_rng(1).normal(size=prob.cost_pq.shape))

        def loss(cpq, cp, cq):
            out = fgmo.fgmo_solve(prob._replace(cost_pq=cpq, cost_p=cp, cost_q=cq), cfg)
            return jnp.sum(out.plan * w)

        args = (prob.cost_pq, prob.cost_p, prob.cost_q)
        grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
        loss = jax.jit(loss)
        rng = np.random.default_rng(3)
        for i in range(3):
            d = rng.normal(size=args[i].shape)
            if i > 0:
                d = d + d.T
            d = jnp.asarray(d / np.linalg.norm(d))
            h = 1e-5
            plus, minus = list(args), list(args)
            plus[i] = args[i] + h * d
            minus[i] = args[i] - h * d
            fd = (loss(*plus) - loss(*minus)) / (2 * h)
            np.testing.assert_allclose(float(jnp.sum(grads[i] * d)), float(fd), rtol=1e-4, atol=1e-8)


def test_padding_invariance():
    prob, _ = copy_problem(m=12, seed=4)
    out = fgmo.solve(prob, CFG)
    pad = lambda a: jnp.pad(a, ((0, 4), (0, 4)), constant_values=3.0)
    mask = jnp.arange(16) < 12
    padded = fgmo.fgmo_problem(pad(prob.cost_pq), pad(prob.cost_p), pad(prob.cost_q), mask, mask)
    out_p = fgmo.solve(padded, CFG)
    np.testing.assert_allclose(np.asarray(out_p.plan[:12, :12]), np.asarray(out.plan), atol=1e-6)
    assert float(out_p.plan[12:].sum() + out_p.plan[:, 12:].sum()) == 0.0
    np.testing.assert_allclose(float(out_p.objective), float(out.objective), rtol=1e-5)


def test_no_nan_small_eps_large_costs_and_bad_input():
    prob, _ = copy_problem(m=16, seed=5)
    for eps, scale in [(1e-3, 1.0), (1e-3, 1e3)]:
        p2 = prob._replace(cost_pq=prob.cost_pq * scale, cost_p=prob.cost_p * scale, cost_q=prob.cost_q * scale)
        out = fgmo.solve(p2, CFG.replace(epsilon=eps))
        for leaf in jax.tree.leaves(out):
            assert np.all(np.isfinite(np.asarray(leaf)))
        assert float(out.marginal_error) < 1e-2
    with pytest.raises(ValueError, match="cost_q"):
        fgmo.solve(prob._replace(cost_q=prob.cost_q[:3]), CFG)
    with pytest.raises(ValueError, match="cost_pq"):
        fgmo.solve(prob._replace(cost_pq=prob.cost_pq.at[1, 1].set(jnp.inf)), CFG)
    with pytest.raises(ValueError, match="'col_mask' has shape \\(15,\\), expected \\(16,\\)"):
        fgmo.solve(prob._replace(col_mask=prob.col_mask[:15]), CFG)
    with pytest.raises(ValueError, match="polytope"):
        fgmo.fgmo_solve(prob, CFG.replace(polytope="banana"))
    # N = 1
    one = fgmo.fgmo_problem(jnp.ones((1, 1)), jnp.zeros((1, 1)), jnp.zeros((1, 1)))
    np.testing.assert_allclose(np.asarray(fgmo.solve(one, CFG).plan), [[1.0]], rtol=1e-6)


def _cloud_pair(n=60, seed=0):
    x, f, y, g, match = noisy_copy(n, feat_noise=0.8, dim=16, seed=seed)
    ref_of_col = match
    corr = np.stack([ref_of_col, np.arange(n)], axis=1).astype(np.int32)  # (ref index, src index)
    return tuple(jnp.asarray(a) for a in (f, x, g, y)), corr


def test_sample_subsets_distinct_and_valid():
    mask = jnp.asarray(np.arange(50) < 37)
    idx, valid = fgmo.sample_subsets(jax.random.key(0), mask, 5, 20)
    idx, valid = np.asarray(idx), np.asarray(valid)
    assert idx.shape == (5, 20) and valid.all()
    for row in idx:
        assert len(set(row)) == 20 and row.max() < 37
    assert len({tuple(sorted(r)) for r in idx}) > 1  # subsets differ
    idx, valid = fgmo.sample_subsets(jax.random.key(1), mask, 3, 45)  # fewer valid rows than m
    assert np.asarray(valid).sum(1).tolist() == [37, 37, 37]
    idx, valid = fgmo.sample_subsets(jax.random.key(1), jnp.ones(4, bool), 2, 6)  # C < m
    assert np.asarray(valid).sum(1).tolist() == [4, 4] and np.asarray(idx).max() < 4


def test_minibatch_recovers_and_maps_scores_back():
    (rf, rp, sf, sp), corr = _cloud_pair(60)
    c = 80  # padded correspondence list with junk indices in the padding
    corr_p = jnp.asarray(np.concatenate([corr, np.full((c - 60, 2), 10**6, np.int32)]))
    mask = jnp.arange(c) < 60
    cfg = CFG.replace(subset_size=32, num_subsets=4)
    out = jax.jit(lambda k: fgmo.fgmo_minibatch(k, Side(rf, rp), Side(sf, sp), corr_p, mask, cfg))(jax.random.key(0))
    assert out.plans.shape == (4, 32, 32) and out.ref_indices.shape == (4, 32)
    assert np.asarray(out.subset_valid).all() and np.asarray(out.node_mask).all()
    # each subset's GT is the identity; the plan's argmax recovers it
    acc = np.mean(np.asarray(out.plans).argmax(2) == np.arange(32)[None])
    assert acc >= 0.95
    # sampled pairs really are GT pairs
    pairs = np.stack([np.asarray(out.ref_indices), np.asarray(out.src_indices)], -1).reshape(-1, 2)
    assert {tuple(p) for p in pairs} <= {tuple(p) for p in corr}
    # per-point scores = mean row sum over occurrences (brute force)
    plans, ri = np.asarray(out.plans), np.asarray(out.ref_indices)
    for i in np.unique(ri)[:10]:
        k, a = np.nonzero(ri == i)
        np.testing.assert_allclose(float(out.ref_scores[i]), plans[k, a].sum(-1).mean(), rtol=1e-5)
    cidx = np.asarray(out.corr_indices)
    j = cidx[0, 0]
    k, a = np.nonzero(cidx == j)
    np.testing.assert_allclose(float(out.corr_scores[j]), plans[k, a, a].mean(), rtol=1e-5)
    assert float(out.corr_scores[70]) == 0.0  # padding never sampled
    dense = np.asarray(fgmo.average_plan(out, 60, 60))
    np.testing.assert_allclose(dense.sum(), 32.0, rtol=1e-4)  # average of K plans of mass m
    k0 = 0
    np.testing.assert_allclose(dense[ri[k0, 0], np.asarray(out.src_indices)[k0, 0]] * 4 >= plans[k0, 0, 0] - 1e-6,
                               True)


def test_minibatch_degenerate_pairs_mask_and_finite_gradients():
    (rf, rp, sf, sp), corr = _cloud_pair(40, seed=1)
    cfg = CFG.replace(subset_size=32, num_subsets=3, num_outer=8)

    def loss(rf, sf, corr, mask):
        out = fgmo.fgmo_minibatch(jax.random.key(3), Side(rf, rp), Side(sf, sp), corr, mask, cfg)
        p = jnp.clip(out.plans, 1e-6, 1 - 1e-6)
        bce = -(out.targets * jnp.log(p) + (1 - out.targets) * jnp.log(1 - p))
        m2 = (out.node_mask[:, :, None] & out.node_mask[:, None, :]) & out.subset_valid[:, None, None]
        return jnp.sum(jnp.where(m2, bce, 0.0)) / jnp.maximum(jnp.sum(m2), 1), out

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    corr_j = jnp.asarray(corr)
    for n_valid, expect_valid in [(40, True), (20, True), (1, False), (0, False)]:
        mask = jnp.arange(40) < n_valid
        (val, out), (gr, gs) = vg(rf, sf, corr_j, mask)
        assert np.isfinite(float(val))
        assert np.all(np.isfinite(np.asarray(gr))) and np.all(np.isfinite(np.asarray(gs)))
        assert np.asarray(out.subset_valid).tolist() == [expect_valid] * 3
        assert np.asarray(out.node_mask).sum(1).tolist() == [min(n_valid, 32) if expect_valid else 0] * 3
        for leaf in jax.tree.leaves(out):
            assert np.all(np.isfinite(np.asarray(leaf)))
        if expect_valid:
            assert float(jnp.abs(gs).sum()) > 0
            # only the valid block of a partial subset carries mass; each of its rows sums to 1
            nm = np.asarray(out.node_mask[0])
            np.testing.assert_allclose(np.asarray(out.plans[0]).sum(1)[nm], 1.0, atol=1e-2)
            assert float(np.asarray(out.plans[0])[~nm].sum()) == 0.0
        else:
            assert float(jnp.abs(out.plans).sum()) == 0.0 and float(jnp.abs(gs).sum()) == 0.0


@pytest.mark.slow
def test_jit_equals_eager():
    prob, _ = copy_problem(m=6, seed=6)
    cfg = CFG.replace(num_outer=3, num_final=2)
    jitted = fgmo.solve(prob, cfg)
    with jax.disable_jit():
        eager = fgmo.fgmo_solve(prob, cfg)
    np.testing.assert_allclose(np.asarray(eager.plan), np.asarray(jitted.plan), atol=1e-6)
