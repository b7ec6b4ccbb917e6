"""Weighted Kabsch and local-to-global registration (lgr.core) against closed forms, SciPy and known
transforms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gmonet_jax.registration.lgr.core import lgr, squared_residuals, to_transform, weighted_kabsch


def _rigid(seed):
    rng = np.random.default_rng(seed)
    return Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3)


def test_kabsch_closed_form_quarter_turn():
    src = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about z
    ref = src @ rz.T + [1.0, 2.0, 3.0]
    rot, t, ok = weighted_kabsch(jnp.asarray(src), jnp.asarray(ref), jnp.ones(4))
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(rot), rz, atol=1e-6)
    np.testing.assert_allclose(np.asarray(t), [1.0, 2.0, 3.0], atol=1e-5)


def test_kabsch_matches_scipy_align_vectors_with_weights():
    rng = np.random.default_rng(0)
    rot_true, t_true = _rigid(1)
    src = rng.normal(size=(40, 3))
    ref = src @ rot_true.T + t_true + 0.05 * rng.normal(size=(40, 3))
    w = rng.uniform(0.1, 2.0, size=40)
    rot, t, ok = weighted_kabsch(jnp.asarray(src, jnp.float32), jnp.asarray(ref, jnp.float32),
                                 jnp.asarray(w, jnp.float32))
    # SciPy's Wahba solver on the weighted-centred vectors (its rotation maps b -> a)
    cs, cr = np.average(src, axis=0, weights=w), np.average(ref, axis=0, weights=w)
    want, _ = Rotation.align_vectors(ref - cr, src - cs, weights=w)
    np.testing.assert_allclose(np.asarray(rot), want.as_matrix(), atol=1e-5)
    np.testing.assert_allclose(np.asarray(t), cr - want.as_matrix() @ cs, atol=1e-5)
    assert bool(ok)


def test_kabsch_never_returns_a_reflection_and_flags_degenerate_sets():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(10, 3))
    mirrored = src * [1.0, 1.0, -1.0]  # the best orthogonal map is a reflection
    rot, t, ok = weighted_kabsch(jnp.asarray(src), jnp.asarray(mirrored), jnp.ones(10))
    assert np.linalg.det(np.asarray(rot)) == pytest.approx(1.0, abs=1e-5) and bool(ok)
    line = np.outer(np.linspace(0, 1, 8), [1.0, 2.0, 3.0])  # collinear: rotation about the line is free
    for s, r, w in ((line, line + 1.0, np.ones(8)),  # collinear
                    (src, src, np.r_[1.0, 1.0, np.zeros(8)]),  # two weighted rows
                    (src, src, np.zeros(10)),  # nothing
                    (np.zeros((5, 3)), np.zeros((5, 3)), np.ones(5))):  # coincident
        rot, t, ok = weighted_kabsch(jnp.asarray(s), jnp.asarray(r), jnp.asarray(w))
        assert not bool(ok)
        assert np.all(np.isfinite(np.asarray(rot))) and np.all(np.isfinite(np.asarray(t)))


def _grouped_problem(seed, groups=30, per=8, inlier_groups=6, noise=0.0):
    """Groups of correspondences: ``inlier_groups`` follow the true transform, the rest are random (80 %
    outliers with the defaults)."""
    rng = np.random.default_rng(seed)
    rot, t = _rigid(seed + 10)
    src = rng.uniform(-2, 2, size=(groups, per, 3))
    ref = rng.uniform(-2, 2, size=(groups, per, 3)) @ rot.T + t  # outliers
    good = rng.choice(groups, inlier_groups, replace=False)
    ref[good] = src[good] @ rot.T + t + noise * rng.normal(size=(inlier_groups, per, 3))
    w = np.ones((groups, per))
    w[:, per - 2:] = 0.0  # padding rows
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, t
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return f(src), f(ref), f(w), transform, good


def test_lgr_recovers_a_rigid_transform_with_80_percent_outliers():
    src, ref, w, transform, good = _grouped_problem(0)
    res = lgr(src, ref, w, acceptance_radius=0.05)
    assert bool(res.ok) and int(res.best_group) in set(good.tolist())
    np.testing.assert_allclose(np.asarray(res.transform), transform, atol=1e-4)
    assert int(res.num_inliers) == len(good) * 6  # every inlier, no padding row
    # with noise the refinement still lands close
    src, ref, w, transform, _ = _grouped_problem(1, noise=0.01)
    res = lgr(src, ref, w, acceptance_radius=0.05)
    assert bool(res.ok) and np.abs(np.asarray(res.transform) - transform).max() < 0.02


def test_lgr_reports_its_best_far_hypothesis_as_the_rival():
    """Four groups follow the true motion, three another one far from it: the estimate is the first, the rival
    the second; with one motion only there is no rival."""
    src, ref, w, transform, good = _grouped_problem(2, inlier_groups=4)
    rot2, t2 = _rigid(99)
    other = [g for g in range(src.shape[0]) if g not in set(good.tolist())][:3]
    ref = ref.at[jnp.asarray(other)].set(src[jnp.asarray(other)] @ jnp.asarray(rot2, jnp.float32).T + t2)
    res = lgr(src, ref, w, acceptance_radius=0.05)
    np.testing.assert_allclose(np.asarray(res.transform), transform, atol=1e-4)
    second = np.eye(4)
    second[:3, :3], second[:3, 3] = rot2, t2
    assert bool(res.rival_ok)
    np.testing.assert_allclose(np.asarray(res.rival), second, atol=1e-4)
    src, ref, w, _, _ = _grouped_problem(3, inlier_groups=20, groups=20)
    assert not bool(lgr(src, ref, w, acceptance_radius=0.05).rival_ok)


def test_lgr_refinement_that_stops_at_its_fixed_point_equals_every_step():
    """The refinement loop stops once the inlier set repeats; the estimate is that of running all the steps:
    an explicit loop of re-weighted Kabsch on the best hypothesis' inliers."""
    src, ref, w, _, _ = _grouped_problem(1, noise=0.03)
    flat_s, flat_r, flat_w = src.reshape(-1, 3), ref.reshape(-1, 3), w.reshape(-1)
    r2 = 0.05 ** 2
    for steps in (0, 1, 2, 3, 10):
        res = lgr(src, ref, w, acceptance_radius=0.05, num_refinements=steps)
        rots, ts, _ = jax.vmap(weighted_kabsch)(src, ref, w)
        rot, t = rots[res.best_group], ts[res.best_group]
        masks = []
        for _ in range(steps):
            mask = (flat_w > 0) & (squared_residuals(rot, t, flat_s, flat_r) < r2)
            masks.append(np.asarray(mask))
            r_new, t_new, ok = weighted_kabsch(flat_s, flat_r, jnp.where(mask, flat_w, 0.0))
            rot, t = (r_new, t_new) if bool(ok) else (rot, t)
        mask = (flat_w > 0) & (squared_residuals(rot, t, flat_s, flat_r) < r2)
        np.testing.assert_allclose(np.asarray(res.transform), np.asarray(to_transform(rot, t)), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(res.inlier_mask), np.asarray(mask))
        if steps == 10:  # the inlier set changes on the first steps and then repeats (the loop stops early)
            assert not np.array_equal(masks[0], masks[1]) and np.array_equal(masks[-1], np.asarray(mask))


def test_lgr_fails_cleanly_without_a_hypothesis():
    src, ref, w, _, _ = _grouped_problem(2)
    res = lgr(src, ref, jnp.zeros_like(w))  # all padding
    assert not bool(res.ok) and np.allclose(np.asarray(res.transform), np.eye(4)) and int(res.num_inliers) == 0
    line = jnp.broadcast_to(jnp.linspace(0.0, 1.0, 8)[:, None] * jnp.array([1.0, 0.0, 0.0]), src.shape)
    res = lgr(line, line + 1.0, w)  # every group collinear
    assert not bool(res.ok) and np.all(np.isfinite(np.asarray(res.transform)))


def test_lgr_jit_equals_eager_and_vmap_equals_loop():
    probs = [_grouped_problem(s, noise=0.01)[:3] for s in range(3)]
    loop = [lgr(*p, acceptance_radius=0.05) for p in probs]
    with jax.disable_jit():
        eager = lgr(*probs[0], acceptance_radius=0.05)
    np.testing.assert_allclose(np.asarray(eager.transform), np.asarray(loop[0].transform), atol=1e-5)
    stacked = [jnp.stack(x) for x in zip(*probs, strict=True)]
    batched = jax.vmap(lambda s, r, w: lgr(s, r, w, acceptance_radius=0.05))(*stacked)
    for i, one in enumerate(loop):
        np.testing.assert_allclose(np.asarray(batched.transform[i]), np.asarray(one.transform), atol=1e-5)
        assert int(batched.num_inliers[i]) == int(one.num_inliers)


def test_squared_residuals_equal_numpy_for_one_and_many_hypotheses():
    rng = np.random.default_rng(7)
    src, ref = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    rots = Rotation.random(4, random_state=7).as_matrix()
    ts = rng.normal(size=(4, 3))
    expect = np.sum((src[None] @ rots.transpose(0, 2, 1) + ts[:, None] - ref[None]) ** 2, axis=-1)  # (4, 50)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    np.testing.assert_allclose(np.asarray(squared_residuals(f(rots), f(ts), f(src), f(ref))), expect, rtol=1e-5,
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(squared_residuals(f(rots[2]), f(ts[2]), f(src), f(ref))), expect[2],
                               rtol=1e-5, atol=1e-5)
