import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.config import PGMOConfig
from gmonet_jax.solvers import costs, pgmo
from gmonet_jax.solvers.costs import Side
from tests.solvers.helpers import noisy_copy, recovered

CFG = PGMOConfig()  # the defaults: eps 0.03, K 20, L 1, warm duals, final rounding
README_CFG = CFG.replace(gw_weight=1.0)  # objective of shared/data/solvers/README.md (= 2 x POT's, alpha 0.5)


def random_problem(n=24, m=20, s=0.6, seed=0, dtype=np.float32):
    x, f, y, g, match = noisy_copy(n, m, outlier_frac=0.3, dim=8, seed=seed)
    cp = costs.intra_affinity(jnp.asarray(f), jnp.asarray(x), 0.5)
    cq = costs.intra_affinity(jnp.asarray(g), jnp.asarray(y), 0.5)
    cpq = costs.inter_affinity(jnp.asarray(f), jnp.asarray(g))
    sc = float(max(cp.max(), cq.max()))
    arr = lambda a: jnp.asarray(np.asarray(a), dtype)
    return pgmo.pgmo_problem(arr(cpq / cpq.max()), arr(cp / sc), arr(cq / sc), s), match


def check_feasible(out, prob, rel=1e-3, mass_tol=1e-4):
    plan = np.asarray(out.plan, np.float64)
    p, q, s = (np.asarray(a, np.float64) for a in (prob.p, prob.q, prob.mass))
    assert plan.min() >= 0
    assert np.all(plan.sum(1) <= p * (1 + rel) + 1e-12)
    assert np.all(plan.sum(0) <= q * (1 + rel) + 1e-12)
    assert abs(plan.sum() - s) <= mass_tol * s
    assert float(out.row_error) <= rel and float(out.col_error) <= rel and float(out.mass_error) <= mass_tol


@pytest.mark.parametrize(
    "name",
    ["pfgw_N256_out30_seed0.npz", "pfgw_N256_out50_seed1.npz",
     pytest.param("pfgw_N128_out30_seed2.npz", marks=pytest.mark.slow)],
)
def test_structured_problems_against_pot(shared_data, name):
    ot = pytest.importorskip("ot")
    d = np.load(shared_data / "solvers" / name)
    prob = pgmo.pgmo_problem(*(jnp.asarray(d[k]) for k in ("CPQ", "C1", "C2")), float(d["s"]),
                             jnp.asarray(d["p"]), jnp.asarray(d["q"]))
    out = pgmo.solve(prob, README_CFG)
    check_feasible(out, prob)
    f64 = lambda k: d[k].astype(np.float64)
    g_pot = ot.gromov.partial_fused_gromov_wasserstein(f64("CPQ"), f64("C1"), f64("C2"), f64("p"), f64("q"),
                                                       m=float(d["s"]), alpha=0.5)
    obj_pot = float(pgmo.pgmo_objective(jnp.asarray(g_pot, jnp.float32), prob, 1.0))
    # Our objective evaluator against POT's square-loss GW tensor (an independent implementation): the README
    # objective is <CPQ, G> + sum (C1 - C2)^2 G G = 2 x POT's fused objective with alpha = 0.5.
    consts = ot.gromov.init_matrix(f64("C1"), f64("C2"), g_pot.sum(1), g_pot.sum(0), "square_loss")
    obj_pot_ref = np.sum(f64("CPQ") * g_pot) + ot.gromov.gwloss(*consts, g_pot)
    np.testing.assert_allclose(obj_pot, obj_pot_ref, rtol=1e-4)
    assert recovered(out.plan, d["match_of_col"]) >= 0.95
    assert recovered(g_pot, d["match_of_col"]) >= 0.95
    assert float(out.objective) <= obj_pot * 1.02
    # the objective history is recorded and ends near the returned objective
    assert out.objectives.shape == (README_CFG.num_outer,)
    assert abs(float(out.objectives[-1]) - float(out.objective)) <= 0.02 * obj_pot


def test_warm_duals_are_what_makes_l1_work(shared_data):
    """The literal Algorithm 1 (no dual carry, no repair) degenerates; ours does not (issue 5 finding)."""
    d = np.load(shared_data / "solvers" / "pfgw_N256_out30_seed0.npz")
    prob = pgmo.pgmo_problem(*(jnp.asarray(d[k]) for k in ("CPQ", "C1", "C2")), float(d["s"]),
                             jnp.asarray(d["p"]), jnp.asarray(d["q"]))
    literal = pgmo.solve(prob, README_CFG.replace(warm_start=False, final_rounding=False, epsilon=0.01,
                                                  num_outer=50))
    ours = pgmo.solve(prob, README_CFG)
    assert float(literal.row_error) > 1.0  # rows far above p
    assert float(ours.pre_round_error) < 0.05  # converged to (almost) feasible before the repair


def test_feasible_on_random_problems():
    for seed in range(2):
        prob, _ = random_problem(seed=seed, s=0.3 + 0.4 * seed)
        check_feasible(pgmo.solve(prob, CFG), prob)


def test_vmap_map_and_split_equal_loop():
    # 3 problems on conftest's 2 host devices: "split" pads to 4, solves 2 per device, and unpads.
    assert jax.local_device_count() == 2
    probs = [random_problem(seed=s, s=0.5 + 0.1 * s)[0] for s in range(3)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *probs)
    loop = [pgmo.solve(p, CFG) for p in probs]
    for method in ("vmap", "map", "split", "auto"):
        out = pgmo.solve_batch(stacked, CFG, method=method)
        assert out.plan.shape[0] == 3 and len(out.plan.devices()) == 1  # back on one device
        for i, ref in enumerate(loop):
            np.testing.assert_allclose(np.asarray(out.plan[i]), np.asarray(ref.plan), atol=1e-6)
            np.testing.assert_allclose(float(out.objective[i]), float(ref.objective), rtol=1e-5)


@pytest.mark.slow
def test_jit_equals_eager():
    prob, _ = random_problem(n=6, m=5)
    cfg = CFG.replace(num_outer=3)
    jitted = pgmo.solve(prob, cfg)
    with jax.disable_jit():
        eager = pgmo.pgmo_solve(prob, cfg)
    np.testing.assert_allclose(np.asarray(eager.plan), np.asarray(jitted.plan), atol=1e-6)


def test_gradient_matches_central_differences():
    with jax.enable_x64(True):
        prob, _ = random_problem(n=7, m=6, s=0.7, dtype=np.float64)
        cfg = CFG.replace(epsilon=0.1, num_outer=10, num_inner=2)
        w = jnp.asarray(np.random.default_rng(1).normal(size=prob.cost_pq.shape))

        def loss(cpq, cp, cq):
            out = pgmo.pgmo_solve(prob._replace(cost_pq=cpq, cost_p=cp, cost_q=cq), cfg)
            return jnp.sum(out.plan * w) + out.objective

        args = (prob.cost_pq, prob.cost_p, prob.cost_q)
        grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
        loss = jax.jit(loss)
        rng = np.random.default_rng(2)
        for i in range(3):
            d = rng.normal(size=args[i].shape)
            if i > 0:
                d = d + d.T  # keep the intra costs symmetric
            d = jnp.asarray(d / np.linalg.norm(d))
            h = 1e-5
            plus = list(args)
            minus = list(args)
            plus[i] = args[i] + h * d
            minus[i] = args[i] - h * d
            fd = (loss(*plus) - loss(*minus)) / (2 * h)
            np.testing.assert_allclose(float(jnp.sum(grads[i] * d)), float(fd), rtol=1e-4, atol=1e-7)


def test_padding_invariance():
    prob, _ = random_problem(n=12, m=10, s=0.5)
    out = pgmo.solve(prob, CFG)
    pad = lambda a, r, c: jnp.pad(a, ((0, r), (0, c)), constant_values=7.0)  # junk values in padding
    padded = pgmo.pgmo_problem(pad(prob.cost_pq, 3, 5), pad(prob.cost_p, 3, 3), pad(prob.cost_q, 5, 5), 0.5,
                               row_mask=jnp.arange(15) < 12, col_mask=jnp.arange(15) < 10)
    out_p = pgmo.solve(padded, CFG)
    np.testing.assert_allclose(np.asarray(out_p.plan[:12, :10]), np.asarray(out.plan), atol=1e-6)
    assert float(jnp.abs(out_p.plan[12:]).sum() + jnp.abs(out_p.plan[:, 10:]).sum()) == 0.0
    np.testing.assert_allclose(float(out_p.objective), float(out.objective), rtol=1e-5)
    assert np.all(np.asarray(out_p.row_scores[12:]) == 0)


def test_no_nan_for_small_eps_and_large_costs():
    base, _ = random_problem(n=16, m=14, s=0.5)
    cfg = CFG.replace(epsilon=1e-3)

    @jax.jit
    def run(scale, eps_scale):
        # the solver only sees cost / eps, so scaling the costs by eps_scale = an eps of 1e-3 / eps_scale
        prob = base._replace(cost_pq=base.cost_pq * scale * eps_scale, cost_p=base.cost_p * scale * eps_scale,
                             cost_q=base.cost_q * scale * eps_scale)
        out = pgmo.pgmo_solve(prob, cfg)
        g = jax.grad(lambda c: jnp.sum(pgmo.pgmo_solve(prob._replace(cost_pq=c), cfg).plan ** 2))(prob.cost_pq)
        return out, g

    for scale, eps_scale in [(1.0, 1.0), (1e3, 1.0), (1e3, 1e-3 / 0.03), (1.0, 1e-3 / 0.03)]:
        out, g = run(scale, eps_scale)
        for leaf in (*jax.tree.leaves(out), g):
            assert np.all(np.isfinite(np.asarray(leaf))), (scale, eps_scale)
        check_feasible(out, base)


def test_degenerate_inputs():
    prob, _ = random_problem(n=8, m=6)
    with pytest.raises(ValueError, match="mass"):
        pgmo.solve(prob._replace(mass=jnp.asarray(0.0)), CFG)
    with pytest.raises(ValueError, match="mass"):
        pgmo.solve(prob._replace(mass=jnp.asarray(1.01)), CFG)
    with pytest.raises(ValueError, match="cost_p"):
        pgmo.solve(prob._replace(cost_p=prob.cost_p[:5, :5]), CFG)
    with pytest.raises(ValueError, match="cost_pq"):
        pgmo.solve(prob._replace(cost_pq=prob.cost_pq.at[0, 0].set(jnp.nan)), CFG)
    with pytest.raises(ValueError, match="'q' has shape \\(5,\\), expected \\(6,\\)"):
        pgmo.solve(prob._replace(q=prob.q[:5]), CFG)
    with pytest.raises(ValueError, match="'mass' has shape \\(1,\\), expected \\(\\)"):
        pgmo.solve(prob._replace(mass=jnp.asarray([0.5])), CFG)
    with pytest.raises(ValueError, match="'p' contains NaN"):
        pgmo.solve(prob._replace(p=prob.p.at[0].set(jnp.nan)), CFG)
    # traced mass: documented clamp to [min_mass, 1] * min(sum p, sum q), no NaN
    f = jax.jit(lambda s: pgmo.pgmo_solve(prob._replace(mass=s), CFG).plan.sum())
    np.testing.assert_allclose(float(f(0.0)), CFG.min_mass, rtol=1e-4)
    np.testing.assert_allclose(float(f(5.0)), 1.0, rtol=1e-4)
    # s = sum p = sum q: full transport
    check_feasible(pgmo.solve(prob._replace(mass=jnp.asarray(1.0)), CFG), prob._replace(mass=jnp.asarray(1.0)))
    # all-equal costs: the uniform plan s p q^T / (sum p sum q) is optimal and a fixed point
    eq = pgmo.pgmo_problem(jnp.ones((5, 4)), jnp.ones((5, 5)), jnp.ones((4, 4)), 0.5)
    out = pgmo.solve(eq, CFG)
    np.testing.assert_allclose(np.asarray(out.plan), np.full((5, 4), 0.5 / 20), rtol=1e-5)
    # N = M = 1
    one = pgmo.pgmo_problem(jnp.ones((1, 1)), jnp.zeros((1, 1)), jnp.zeros((1, 1)), 0.4)
    np.testing.assert_allclose(np.asarray(pgmo.solve(one, CFG).plan), [[0.4]], rtol=1e-5)
    # every node padded on one side: the mass cap is 0 -> clamp gives an all-zero plan, finite
    empty = pgmo.pgmo_problem(jnp.ones((3, 3)), jnp.ones((3, 3)), jnp.ones((3, 3)), 0.5, col_mask=jnp.zeros(3, bool))
    out = jax.jit(lambda pr: pgmo.pgmo_solve(pr, CFG))(empty)
    assert np.all(np.isfinite(np.asarray(out.plan))) and float(out.plan.sum()) == 0.0


def test_pgmo_from_features_shapes_scores_and_gradients():
    x, f, y, g, match = noisy_copy(40, 36, outlier_frac=0.3, dim=16, seed=3)
    n_pad = 48
    padn = lambda a: jnp.asarray(np.pad(a, ((0, n_pad - a.shape[0]), (0, 0))))
    rf, rp, sf, sp = padn(f), padn(x), padn(g), padn(y)
    rm, sm = jnp.arange(n_pad) < 40, jnp.arange(n_pad) < 36
    ro = jnp.where(rm, 0.8, 0.0)
    so = jnp.where(sm, 0.8, 0.0)
    cfg = PGMOConfig(alpha=0.5)

    def run(rf, sf, s):
        return pgmo.pgmo_from_features(Side(rf, rp, ro, rm), Side(sf, sp, so, sm), s, cfg)

    out = jax.jit(run)(rf, sf, 0.6)
    assert out.plan.shape == (n_pad, n_pad) and out.row_scores.shape == (n_pad,)
    rs, cs = np.asarray(out.row_scores), np.asarray(out.col_scores)
    assert rs.min() >= 0 and rs.max() <= 1 and cs.min() >= 0 and cs.max() <= 1
    assert np.all(rs[40:] == 0) and np.all(cs[36:] == 0)
    np.testing.assert_allclose(float(out.plan.sum()), 0.6, rtol=1e-4)
    assert recovered(np.asarray(out.plan)[:40, :36], match) >= 0.9
    # BCE on the scores, differentiated to the features (as the PGM loss does)
    target = jnp.asarray(np.pad(match >= 0, (0, n_pad - 36)).astype(np.float32))

    def loss(rf, sf):
        o = run(rf, sf, jnp.asarray(0.6))
        c = jnp.clip(o.col_scores, 1e-6, 1 - 1e-6)
        return -jnp.sum(jnp.where(sm, target * jnp.log(c) + (1 - target) * jnp.log(1 - c), 0.0))

    w = jnp.asarray(np.random.default_rng(0).normal(size=(n_pad, n_pad)))

    def loss_plan(rf, sf):
        o = run(rf, sf, jnp.asarray(0.6))
        return o.objective + jnp.sum(o.plan * w)

    gr, gs = jax.jit(jax.grad(lambda a, b: loss(a, b) + loss_plan(a, b), argnums=(0, 1)))(rf, sf)
    for a in (gr, gs):
        assert np.all(np.isfinite(np.asarray(a)))
    # gradients reach the real features and nothing leaks into the padding
    assert float(jnp.abs(gs[:36]).sum()) > 0 and float(jnp.abs(gr[:40]).sum()) > 0
    assert float(jnp.abs(gs[36:]).sum()) == 0.0 and float(jnp.abs(gr[40:]).sum()) == 0.0


def test_no_retrace_for_new_values():
    prob, _ = random_problem(n=9, m=7, s=0.4)
    pgmo.solve(prob, CFG)
    before = pgmo._front.solve_jit._cache_size()
    for s in (0.2, 0.5, 0.9):
        pgmo.solve(prob._replace(mass=jnp.asarray(s, jnp.float32), cost_pq=prob.cost_pq * s), CFG)
    assert pgmo._front.solve_jit._cache_size() == before
