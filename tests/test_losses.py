"""Each loss against a naive loop / hand-computed value, plus masking and empty-support behaviour."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax import losses
from gmonet_jax.config import LossConfig

CFG = LossConfig()


def _naive_circle(fr, fs, ov, mr, ms, cfg, xyz=None):
    """Per-anchor loops, written from the circle-loss formula with the reference's self-paced weights;
    ``xyz`` (Nr, Ns) superpoint distances for the paper's radius sets r_p, r_n."""
    g = cfg.circle_log_scale
    xyz = np.zeros(ov.shape) if xyz is None else xyz
    rp = np.inf if cfg.circle_pos_radius is None else cfg.circle_pos_radius
    rn = -np.inf if cfg.circle_neg_radius is None else cfg.circle_neg_radius

    def side(a, b, o, ma, mb, x):
        vals = []
        for i in range(len(a)):
            if not ma[i]:
                continue
            pos_terms, neg_terms = [], []
            for j in range(len(b)):
                if not mb[j]:
                    continue
                d = np.linalg.norm(a[i] - b[j])
                if o[i, j] > cfg.circle_pos_threshold and x[i, j] < rp:
                    w = max(d - cfg.circle_pos_optimal, 0.0) * math.sqrt(o[i, j])
                    pos_terms.append(g * (d - cfg.circle_pos_margin) * w)
                elif o[i, j] <= 0 and x[i, j] > rn:
                    w = max(cfg.circle_neg_optimal - d, 0.0)
                    neg_terms.append(g * (cfg.circle_neg_margin - d) * w)
            if pos_terms and neg_terms:
                lse = np.log(np.sum(np.exp(pos_terms))) + np.log(np.sum(np.exp(neg_terms)))
                vals.append(np.log1p(np.exp(lse)) / g)
        return np.mean(vals) if vals else 0.0

    return 0.5 * (side(fr, fs, ov, mr, ms, xyz) + side(fs, fr, ov.T, ms, mr, xyz.T))


def test_circle_loss_matches_naive_loop():
    rng = np.random.default_rng(0)
    nr, ns, d = 7, 6, 4
    fr = rng.normal(size=(nr, d))
    fr /= np.linalg.norm(fr, axis=1, keepdims=True)
    fs = rng.normal(size=(ns, d))
    fs /= np.linalg.norm(fs, axis=1, keepdims=True)
    ov = np.where(rng.uniform(size=(nr, ns)) < 0.4, rng.uniform(0.0, 0.9, size=(nr, ns)), 0.0)
    mr = np.array([1, 1, 1, 1, 1, 1, 0], bool)  # last ref row is padding
    ms = np.array([1, 1, 1, 1, 1, 0], bool)
    # padding rows carry garbage overlap that must be ignored
    ov[6, :] = 0.8
    ov[:, 5] = 0.0
    got, n = losses.overlap_aware_circle_loss(
        jnp.asarray(fr, jnp.float32), jnp.asarray(fs, jnp.float32), jnp.asarray(ov, jnp.float32),
        jnp.asarray(mr), jnp.asarray(ms), CFG)
    want = _naive_circle(fr, fs, ov, mr, ms, CFG)
    assert float(got) == pytest.approx(want, rel=1e-4)
    assert int(n) > 0


def _circle_problem(seed, nr=9, ns=8):
    rng = np.random.default_rng(seed)
    fr = rng.normal(size=(nr, 4))
    fs = rng.normal(size=(ns, 4))
    fr /= np.linalg.norm(fr, axis=1, keepdims=True)
    fs /= np.linalg.norm(fs, axis=1, keepdims=True)
    ov = np.where(rng.uniform(size=(nr, ns)) < 0.5, rng.uniform(0.0, 0.9, size=(nr, ns)), 0.0)
    pr, ps = rng.uniform(0, 2, size=(nr, 3)), rng.uniform(0, 2, size=(ns, 3))
    return fr, fs, ov, np.ones(nr, bool), np.ones(ns, bool), pr, ps


def test_circle_loss_radius_sets_match_naive_loop():
    """The paper's xi_p (within r_p) and xi_n (beyond r_n) against the loop; each radius changes the loss."""
    fr, fs, ov, mr, ms, pr, ps = _circle_problem(1)
    xyz = np.linalg.norm(pr[:, None] - ps[None], axis=-1)
    j = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    values = set()
    for rp, rn in ((None, None), (1.2, None), (None, 0.8), (1.2, 1.5)):
        cfg = CFG.replace(circle_pos_radius=rp, circle_neg_radius=rn)
        got, _ = losses.overlap_aware_circle_loss(j(fr), j(fs), j(ov), jnp.asarray(mr), jnp.asarray(ms), cfg,
                                                  ref_points=j(pr), src_points_in_ref=j(ps))
        want = _naive_circle(fr, fs, ov, mr, ms, cfg, xyz)
        assert float(got) == pytest.approx(want, rel=1e-4)
        values.add(round(float(got), 5))
    assert len(values) == 4
    with pytest.raises(ValueError, match="superpoints"):
        losses.overlap_aware_circle_loss(j(fr), j(fs), j(ov), jnp.asarray(mr), jnp.asarray(ms),
                                         CFG.replace(circle_pos_radius=1.0))


def test_circle_loss_sampled_anchors():
    """n_p anchors per side: exactly n_p count, the draw changes with the key; n_p above the count: all."""
    fr, fs, ov, mr, ms, _, _ = _circle_problem(2)
    j = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    full, n_full = losses.overlap_aware_circle_loss(j(fr), j(fs), j(ov), jnp.asarray(mr), jnp.asarray(ms), CFG)
    cfg = CFG.replace(circle_anchors=3)
    outs = {}
    for seed in range(6):
        got, n = losses.overlap_aware_circle_loss(j(fr), j(fs), j(ov), jnp.asarray(mr), jnp.asarray(ms), cfg,
                                                  key=jax.random.key(seed))
        assert int(n) == 6  # 3 per side (both sides have more anchors than that)
        outs[seed] = float(got)
    assert int(n_full) > 6 and len(set(outs.values())) > 1
    big = CFG.replace(circle_anchors=100)  # more than the superpoints: every anchor, the full loss
    got, _ = losses.overlap_aware_circle_loss(j(fr), j(fs), j(ov), jnp.asarray(mr), jnp.asarray(ms), big,
                                              key=jax.random.key(0))
    assert float(got) == pytest.approx(float(full), rel=1e-6)


def test_circle_loss_no_positives_is_zero_not_nan():
    f = jnp.eye(4, dtype=jnp.float32)
    loss, n = losses.overlap_aware_circle_loss(f, f, jnp.zeros((4, 4)), jnp.ones(4, bool), jnp.ones(4, bool), CFG)
    assert float(loss) == 0.0 and int(n) == 0
    g = jax.grad(lambda x: losses.overlap_aware_circle_loss(x, f, jnp.zeros((4, 4)), jnp.ones(4, bool),
                                                            jnp.ones(4, bool), CFG)[0])(f)
    assert np.all(np.isfinite(g))


def test_circle_loss_pulls_positives_together():
    # Gradient descent on the loss must reduce the distance of a positive pair.
    fr = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    fs = jnp.array([[0.6, 0.8], [-1.0, 0.0]])
    ov = jnp.array([[0.5, 0.0], [0.0, 0.0]])
    m = jnp.ones(2, bool)
    g = jax.grad(lambda a: losses.overlap_aware_circle_loss(a, fs, ov, m, m, CFG)[0])(fr)
    moved = fr - 0.01 * g
    assert jnp.linalg.norm(moved[0] - fs[0]) < jnp.linalg.norm(fr[0] - fs[0])


def test_partial_matching_loss_hand_computed():
    rows = jnp.array([0.9, 0.2, 0.5])
    cols = jnp.array([0.7, 0.1])
    lr = jnp.array([True, False, True])
    lc = jnp.array([True, False])
    mr = jnp.array([True, True, False])  # third row padding
    mc = jnp.array([True, True])
    loss, n = losses.partial_matching_loss(rows, cols, lr, lc, mr, mc)
    want_r = (-math.log(0.9) - math.log(0.8)) / 2
    want_c = (-math.log(0.7) - math.log(0.9)) / 2
    assert float(loss) == pytest.approx(0.5 * (want_r + want_c), rel=1e-5)
    assert int(n) == 4


def test_minibatch_matching_loss_hand_computed():
    plan = np.array([[0.6, 0.2], [0.1, 0.3]])
    plans = jnp.asarray(np.stack([plan, np.full((2, 2), 0.25)]), jnp.float32)
    valid = jnp.array([True, False])  # second subset invalid, must not count

    def direction(p):
        p = p / p.sum(1, keepdims=True)
        pos = -(np.log(p[0, 0]) + np.log(p[1, 1])) / 2
        neg = -(np.log(1 - p[0, 1]) + np.log(1 - p[1, 0])) / 2
        return pos + neg

    want = 0.5 * (direction(plan) + direction(plan.T))
    loss, n = losses.minibatch_matching_loss(plans, valid)
    assert float(loss) == pytest.approx(want, rel=1e-5)
    assert int(n) == 1
    loss0, n0 = losses.minibatch_matching_loss(plans, jnp.zeros(2, bool))
    assert float(loss0) == 0.0 and int(n0) == 0


def test_overlap_loss_hand_computed_and_masked():
    logits = jnp.array([[2.0, -1.0, 5.0], [0.0, 0.0, 0.0]])
    labels = jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    mask = jnp.array([[True, True, False], [True, True, True]])
    sp = lambda x: math.log1p(math.exp(x))  # softplus
    want0 = (sp(-2.0) + sp(-1.0)) / 2
    want1 = (sp(0.0) * 3) / 3
    loss, n = losses.overlap_loss(logits, labels, mask)
    assert float(loss) == pytest.approx(0.5 * (want0 + want1), rel=1e-5)
    assert int(n) == 5


def test_combine_switches_terms():
    c, p, m, o = (jnp.array(v) for v in (1.0, 2.0, 3.0, 4.0))
    assert float(losses.combine(c, p, m, o, CFG)) == 10.0
    cfg = CFG.replace(use_pgm=False, use_mbm=False, lambda_f=2.0)
    assert float(losses.combine(c, p, m, o, cfg)) == 1.0 + 2.0 * 4.0


def test_term_weight_warms_up_then_ramps_linearly():
    cfg = CFG.replace(pgm_warmup_steps=3, pgm_ramp_steps=4)
    got = [float(losses.term_weight(t, "pgm", cfg)) for t in range(9)]
    assert got == pytest.approx([0, 0, 0, 0.25, 0.5, 0.75, 1, 1, 1])
    assert [float(losses.term_weight(t, "mbm", cfg)) for t in range(3)] == [1, 1, 1]  # terms have their own
    assert [float(losses.term_weight(t, "mbm", CFG.replace(mbm_warmup_steps=2))) for t in range(4)] == [0, 0, 1, 1]
    assert float(losses.term_weight(0, "pgm", CFG)) == 1.0  # the paper's constant weights
    assert float(losses.term_weight(5, "pgm", cfg.replace(pgm_weight=0.2))) == pytest.approx(0.15)
    assert losses.is_scheduled("pgm", cfg) and not losses.is_scheduled("mbm", cfg)
    assert losses.is_scheduled("mbm", CFG.replace(mbm_weight=0.0))
    c, p, m, o = (jnp.array(v) for v in (1.0, 2.0, 3.0, 4.0))
    assert float(losses.combine(c, p, m, o, CFG, 0.5, 0.25)) == pytest.approx(1.0 + 0.5 * 2 + 0.25 * 3 + 4.0)


def test_transported_mass_and_labels():
    ov = jnp.array([[0.5, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.0, 0.0]])
    mr = jnp.array([True, True, True])
    ms = jnp.array([True, True, False])
    lr, ls = losses.superpoint_match_labels(ov, mr, ms, 0.1)
    assert lr.tolist() == [True, False, False] and ls.tolist() == [True, False, False]
    s = losses.transported_mass(ov, mr, ms, 0.1)
    assert float(s) == pytest.approx(min(1 / 3, 1 / 2))
    assert float(losses.transported_mass(jnp.zeros((3, 3)), mr, ms, 0.1)) == pytest.approx(0.05)


def test_coarse_matching_precision():
    fr = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    fs = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    ov = jnp.array([[0.3, 0.0], [0.2, 0.0], [0.0, 0.0]])  # row 1 partner is src 0 but features say src 1
    prec, n = losses.coarse_matching_precision(fr, fs, ov, jnp.ones(3, bool), jnp.ones(2, bool))
    assert float(prec) == pytest.approx(0.5) and int(n) == 2


def test_minibatch_matching_loss_ignores_padded_positions():
    plan = np.array([[0.6, 0.2], [0.1, 0.3]])
    big = np.zeros((3, 3))
    big[:2, :2] = plan
    big[2, :] = [0.9, 0.9, 0.01]  # a padded position with garbage that must not count
    big[:, 2] = [0.9, 0.9, 0.01]
    nm = jnp.array([[True, True, False]])
    got, _ = losses.minibatch_matching_loss(jnp.asarray(big[None], jnp.float32), jnp.array([True]), nm)
    want, _ = losses.minibatch_matching_loss(jnp.asarray(plan[None], jnp.float32), jnp.array([True]))
    assert float(got) == pytest.approx(float(want), rel=1e-5)


def _naive_plain_circle(fr, fs, xyz, cfg):
    """The circle loss without overlap weights (Predator's), per-anchor loops: positives within
    ``fine_circle_pos_radius``, negatives beyond ``fine_circle_neg_radius``."""
    g = cfg.circle_log_scale

    def side(a, b, x):
        vals = []
        for i in range(len(a)):
            pos_terms, neg_terms = [], []
            for j in range(len(b)):
                d = np.linalg.norm(a[i] - b[j])
                if x[i, j] < cfg.fine_circle_pos_radius:
                    pos_terms.append(g * (d - cfg.circle_pos_margin) * max(d - cfg.circle_pos_optimal, 0.0))
                elif x[i, j] > cfg.fine_circle_neg_radius:
                    neg_terms.append(g * (cfg.circle_neg_margin - d) * max(cfg.circle_neg_optimal - d, 0.0))
            if pos_terms and neg_terms:
                lse = np.log(np.sum(np.exp(pos_terms))) + np.log(np.sum(np.exp(neg_terms)))
                vals.append(np.log1p(np.exp(lse)) / g)
        return np.mean(vals) if vals else 0.0

    return 0.5 * (side(fr, fs, xyz) + side(fs, fr, xyz.T))


def _fine_problem(seed, nr=40, ns=35, c=12, pad=4):
    rng = np.random.default_rng(seed)
    fr, fs = rng.normal(size=(nr, 8)), rng.normal(size=(ns, 8))
    fr /= np.linalg.norm(fr, axis=1, keepdims=True)
    fs /= np.linalg.norm(fs, axis=1, keepdims=True)
    pr = rng.uniform(0, 0.4, size=(nr, 3))
    corr = np.stack([rng.choice(nr, c, replace=False), rng.choice(ns, c, replace=False)], 1)
    ps = rng.uniform(0, 0.4, size=(ns, 3))
    ps[corr[:, 1]] = pr[corr[:, 0]] + rng.normal(scale=0.01, size=(c, 3))  # the GT pairs lie close
    corr_padded = np.concatenate([corr, rng.integers(0, 30, size=(pad, 2))])  # padding rows carry garbage
    mask = np.arange(c + pad) < c
    return fr, fs, pr, ps, corr, corr_padded, mask


def test_fine_circle_loss_matches_naive_loop_on_the_gt_pairs():
    """Every real GT pair drawn (points >= pairs): the plain circle loss of their ref rows and src columns, the
    padding rows never used; the radius sets decide positives and negatives."""
    fr, fs, pr, ps, corr, corr_padded, mask = _fine_problem(0)
    j = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    xyz = np.linalg.norm(pr[corr[:, 0]][:, None] - ps[corr[:, 1]][None], axis=-1)
    for cfg in (CFG.replace(fine_circle_points=64), CFG.replace(fine_circle_points=16, fine_circle_neg_radius=0.2)):
        got, n = losses.fine_circle_loss(jax.random.PRNGKey(3), j(fr), j(fs), j(pr), j(ps),
                                         jnp.asarray(corr_padded, jnp.int32), jnp.asarray(mask), cfg)
        want = _naive_plain_circle(fr[corr[:, 0]], fs[corr[:, 1]], xyz, cfg)
        assert want > 0 and float(got) == pytest.approx(want, rel=1e-4)
        assert int(n) == 2 * len(corr)  # every drawn pair is an anchor both ways (its own partner + negatives)


def test_fine_circle_loss_draws_its_points_and_is_zero_without_gt_pairs():
    fr, fs, pr, ps, corr, corr_padded, mask = _fine_problem(1)
    j = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    args = (j(fr), j(fs), j(pr), j(ps), jnp.asarray(corr_padded, jnp.int32))
    cfg = CFG.replace(fine_circle_points=5)
    draws = {round(float(losses.fine_circle_loss(jax.random.PRNGKey(k), *args, jnp.asarray(mask), cfg)[0]), 6)
             for k in range(6)}
    counts = {int(losses.fine_circle_loss(jax.random.PRNGKey(k), *args, jnp.asarray(mask), cfg)[1])
              for k in range(6)}
    # 5 pairs drawn, a new draw per key; an anchor without a negative among the 5 is not counted
    assert len(draws) > 1 and max(counts) == 10 and min(counts) > 0
    value, n = losses.fine_circle_loss(jax.random.PRNGKey(0), *args, jnp.zeros_like(jnp.asarray(mask)), cfg)
    assert float(value) == 0.0 and int(n) == 0
    grad = jax.grad(lambda f: losses.fine_circle_loss(jax.random.PRNGKey(0), f, *args[1:], jnp.asarray(mask),
                                                      cfg)[0])(args[0])
    assert np.all(np.isfinite(np.asarray(grad))) and float(jnp.abs(grad).sum()) > 0


def test_combine_adds_the_fine_circle_loss_only_when_switched_on():
    c, p, m, o, fc = (jnp.array(v) for v in (1.0, 2.0, 3.0, 4.0, 5.0))
    assert float(losses.combine(c, p, m, o, CFG, fine_circle=fc)) == 10.0
    cfg = CFG.replace(use_mbm=False, use_fine_circle=True, lambda_f=2.0)
    assert float(losses.combine(c, p, m, o, cfg, fine_circle=fc)) == 1.0 + 2.0 + 2.0 * (4.0 + 5.0)
