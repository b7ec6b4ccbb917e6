"""Seeded consistency groups (lgr.consistency) against a brute-force loop and known transforms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gmonet_jax.registration.lgr.consistency import (
    Correspondences,
    candidate_correspondences,
    consistency_degree,
    consistency_groups,
    register_consistency,
)
from gmonet_jax.registration.lgr.core import lgr
from tests.registration.conftest import lgr_config, perfect_outputs


def _errors(est, t):
    rot = np.degrees(np.arccos(np.clip((np.trace(est[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1)))
    return rot, np.linalg.norm(est[:3, 3] - t[:3, 3])


@pytest.mark.parametrize("m,match_to", [(20, "all"), (60, "all"), (20, "candidates"), (48, "candidates")])
def test_candidate_correspondences_equal_a_brute_force_loop(m, match_to):
    """m = 60: every point (the one-matrix path); 48: some src candidates are padding rows."""
    rng = np.random.default_rng(0)
    n, d = 60, 8
    pts = [rng.normal(size=(n, 3)).astype(np.float32) for _ in range(2)]
    feats = [rng.normal(size=(n, d)).astype(np.float32) for _ in range(2)]
    scores = [rng.uniform(0.1, 1.0, size=n).astype(np.float32) for _ in range(2)]
    masks = [np.arange(n) < 50, np.arange(n) < 45]  # padded tails must never be chosen
    corr = candidate_correspondences(*(jnp.asarray(a) for a in (pts[0], feats[0], scores[0], masks[0],
                                                                pts[1], feats[1], scores[1], masks[1])), m,
                                     match_to=match_to)
    # oracle: the m best real points per cloud, each matched to its most similar real point of the other cloud;
    # a src candidate whose match is a ref candidate that chose it back is already counted (weight 0)
    cand = [np.argsort(-np.where(masks[c], scores[c], -np.inf))[:m] for c in (0, 1)]
    unit = [feats[c] / np.linalg.norm(feats[c], axis=1, keepdims=True) for c in (0, 1)]
    real = [np.flatnonzero(masks[c]) for c in (0, 1)]
    if match_to == "candidates":  # a candidate's partner is one of the other cloud's real candidates
        real = [np.array([i for i in cand[c] if masks[c][i]]) for c in (0, 1)]
    best = {}
    expect = []
    for c, o in ((0, 1), (1, 0)):
        for i in cand[c]:
            j = int(real[o][np.argmax(unit[o][real[o]] @ unit[c][i])])
            best[(c, int(i))] = j
            cos = float(unit[o][j] @ unit[c][i])
            w = (1 + cos) / 2 * scores[c][i] * scores[o][j]
            if not masks[c][i] or (c == 1 and best.get((0, j)) == int(i)):
                w = 0.0  # padding (m exceeds the real count), or the mutual pair again
            expect.append((pts[1][j], pts[0][i], w) if c == 0 else (pts[1][i], pts[0][j], w))
    np.testing.assert_allclose(np.asarray(corr.src), np.stack([e[0] for e in expect]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(corr.ref), np.stack([e[1] for e in expect]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(corr.weights), [e[2] for e in expect], rtol=1e-5, atol=1e-7)


def _noisy_correspondences(seed, num=1500, inlier_ratio=0.08, noise=0.0):
    """``num`` correspondences in a 3 m room, ``inlier_ratio`` of them under a random rigid transform."""
    rng = np.random.default_rng(seed)
    rot = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3)
    src = rng.uniform(0, 3, size=(num, 3))
    ref = rng.uniform(0, 3, size=(num, 3)) @ rot.T + t
    good = rng.choice(num, int(inlier_ratio * num), replace=False)
    ref[good] = src[good] @ rot.T + t + noise * rng.normal(size=(len(good), 3))
    w = rng.uniform(0.2, 1.0, size=num)
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, t
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Correspondences(f(src), f(ref), f(w)), transform, good


def test_consistency_groups_recover_a_transform_from_92_percent_outliers():
    corr, transform, good = _noisy_correspondences(0)
    gs, gr, gw = consistency_groups(corr, tau=0.05, num_seeds=256, pool=64, group_size=16)
    assert gs.shape == (256, 16, 3) and gw.shape == (256, 16)
    res = lgr(gs, gr, gw, acceptance_radius=0.05, corr=tuple(corr))
    assert bool(res.ok)
    np.testing.assert_allclose(np.asarray(res.transform), transform, atol=1e-3)
    # the inliers are the planted ones, over all correspondences (not the groups)
    assert set(np.flatnonzero(np.asarray(res.inlier_mask)).tolist()) == set(good.tolist())
    # the per-coarse-match grouping of the same correspondences (groups of 16 in input order) finds nothing
    flat = lgr(corr.src[:1488].reshape(-1, 16, 3), corr.ref[:1488].reshape(-1, 16, 3),
               corr.weights[:1488].reshape(-1, 16), acceptance_radius=0.05)
    assert not np.allclose(np.asarray(flat.transform), transform, atol=1e-2)
    # with noise, the refinement still lands close
    corr, transform, _ = _noisy_correspondences(1, noise=0.01)
    gs, gr, gw = consistency_groups(corr, tau=0.05)
    res = lgr(gs, gr, gw, acceptance_radius=0.05, corr=tuple(corr))
    rot_err, t_err = _errors(np.asarray(res.transform), transform)
    assert bool(res.ok) and rot_err < 1.0 and t_err < 0.03


def test_consistency_degree_equals_a_loop_and_ranks_the_inliers_first():
    corr, _, good = _noisy_correspondences(3, num=300, inlier_ratio=0.1)
    corr = corr._replace(weights=corr.weights.at[:5].set(0.0))  # padding rows: degree 0, never counted
    deg = np.asarray(consistency_degree(corr, tau=0.05, sample=100))
    s, r, w = (np.asarray(a, np.float64) for a in corr)
    sample = np.arange(0, 300, 3)  # the default reference set: every (C / sample)-th correspondence
    for i in range(len(w)):
        expect = 0 if w[i] <= 0 else sum(
            w[j] > 0 and abs(np.linalg.norm(r[i] - r[j]) - np.linalg.norm(s[i] - s[j])) < 0.05 for j in sample)
        assert deg[i] == expect, i
    # counted in blocks: 7 blocks of 43 rows (one padding row) give the same degrees as one block
    np.testing.assert_array_equal(np.asarray(consistency_degree(corr, tau=0.05, sample=100, chunk=45)), deg)
    # the ranking: 8 % planted inliers among 1500 random matches come first (their weights are uninformative)
    big, _, good = _noisy_correspondences(5, num=1500, inlier_ratio=0.08)
    top = np.argsort(-np.asarray(consistency_degree(big, tau=0.05, sample=500)))[:len(good)]
    assert len(set(top.tolist()) & set(good.tolist())) >= 0.9 * len(good)
    heaviest = np.asarray(consistency_degree(corr, tau=0.05, sample=100, reference="heaviest"))
    rows = np.argsort(-w, kind="stable")[:100]
    assert heaviest[7] == (0 if w[7] <= 0 else sum(
        w[j] > 0 and abs(np.linalg.norm(r[7] - r[j]) - np.linalg.norm(s[7] - s[j])) < 0.05 for j in rows))


def test_consistency_groups_without_correspondences_fail_cleanly():
    corr, _, _ = _noisy_correspondences(2, num=200)
    empty = corr._replace(weights=jnp.zeros_like(corr.weights))
    gs, gr, gw = consistency_groups(empty, tau=0.05, num_seeds=32)
    assert float(jnp.max(gw)) == 0.0
    res = lgr(gs, gr, gw, acceptance_radius=0.05, corr=tuple(empty))
    assert not bool(res.ok) and np.allclose(np.asarray(res.transform), np.eye(4))


def test_register_consistency_recovers_the_pair_and_vmaps():
    """Perfect fine features on a real test-preset pyramid -> the GT transform; vmap over pairs == one pair;
    jit == eager."""
    out, _, t, _ = perfect_outputs(0)
    config = lgr_config(acceptance_radius=0.1, candidates=512, seeds=64)
    res, corr = register_consistency(out, config)
    rot_err, t_err = _errors(np.asarray(res.transform), t)
    assert bool(res.ok) and rot_err < 2.0 and t_err < 0.05 and int(res.num_inliers) > 100
    assert corr.weights.shape == (1024,)
    stack = lambda x: jax.tree.map(lambda a: jnp.stack([a, a]), x)  # noqa: E731
    both, _ = jax.vmap(lambda o: register_consistency(o, config))(stack(out))
    np.testing.assert_allclose(np.asarray(both.transform[1]), np.asarray(res.transform), atol=1e-5)
    with jax.disable_jit():
        eager, _ = register_consistency(out, config)
    np.testing.assert_allclose(np.asarray(eager.transform), np.asarray(res.transform), atol=1e-4)


def test_mutual_argmax_in_chunks_equals_the_full_matrix():
    from gmonet_jax.registration.lgr.consistency import _mutual_argmax

    rng = np.random.default_rng(4)
    a, b = (rng.normal(size=(k, 8)).astype(np.float32) for k in (70, 50))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    am, bm = np.arange(70) < 61, np.arange(50) < 47
    sim = np.where(am[:, None] & bm[None, :], a @ b.T, -np.inf)
    for chunk in (16, 32, 512):  # 70 rows: 5 blocks of 14; 3 of 24 with 2 padding rows; one block
        rows, cols = _mutual_argmax(jnp.asarray(a), jnp.asarray(am), jnp.asarray(b), jnp.asarray(bm), chunk=chunk)
        np.testing.assert_array_equal(np.asarray(rows)[am], np.argmax(sim, axis=1)[am])
        np.testing.assert_array_equal(np.asarray(cols)[bm], np.argmax(sim, axis=0)[bm])


def test_balanced_chunks_cover_the_rows_in_the_fewest_equal_blocks():
    from gmonet_jax.registration.lgr.consistency import _balanced_chunk

    for n, most in ((2000, 512), (4000, 512), (70, 16), (70, 32), (300, 45), (7, 512), (512, 512), (513, 512)):
        c = _balanced_chunk(n, most)
        blocks = -(-n // c)
        assert c <= most and blocks == -(-n // most) and blocks * c - n < blocks, (n, most, c)
    assert _balanced_chunk(2000, 512) == 500 and _balanced_chunk(0, 512) == 1


@pytest.mark.parametrize("d,k", [(100, 16), (64, 64), (7, 3)])
def test_first_true_equals_top_k_of_values_sorted_in_descending_order(d, k):
    """The pools' selection: on values sorted best first (with ties), the first k True entries of a row are the
    top_k of the masked values - positions in order, and which slots exist (rows with fewer than k Trues)."""
    from gmonet_jax.registration.lgr.consistency import _first_true

    rng = np.random.default_rng(d)
    v = -np.sort(-rng.integers(0, 6, size=d)).astype(np.float32)  # descending, many ties
    mask = rng.uniform(size=(12, d)) < rng.uniform(0.02, 0.9, size=(12, 1))
    mask[0], mask[1] = False, True  # no True, every True
    pos, ok = (np.asarray(x) for x in jax.jit(_first_true, static_argnums=1)(jnp.asarray(mask), k))
    _, idx = jax.lax.top_k(jnp.where(jnp.asarray(mask), jnp.asarray(v)[None], -1.0), k)
    idx = np.asarray(idx)
    np.testing.assert_array_equal(ok, np.take_along_axis(mask, idx, axis=1))
    np.testing.assert_array_equal(pos[ok], idx[ok])
    assert ok.sum(axis=1).tolist() == np.minimum(mask.sum(axis=1), k).tolist()
    assert pos.min() >= 0 and pos.max() < d


def test_sampled_candidates_follow_the_scores_and_skip_padding():
    from gmonet_jax.registration.lgr.consistency import candidate_indices

    scores = jnp.asarray([0.1, 0.2, 0.3, 0.4, 0.0, 0.9, 0.9], jnp.float32)
    mask = jnp.asarray([True, True, True, True, True, False, False])  # the heavy tail is padding
    draw = jax.jit(jax.vmap(lambda k: candidate_indices(scores, mask, 1, "sample", k)))
    first = np.asarray(draw(jax.random.split(jax.random.PRNGKey(1), 20000)))[:, 0]
    freq = np.bincount(first, minlength=7) / len(first)
    np.testing.assert_allclose(freq[:4], [0.1, 0.2, 0.3, 0.4], atol=0.015)  # proportional to the score
    assert freq[4:].sum() == 0  # a zero score and padding are never drawn while positive scores remain
    four = np.asarray(candidate_indices(scores, mask, 5, "sample"))
    assert sorted(four[:4]) == [0, 1, 2, 3] and four[4] == 4  # the zero-score real row after the positive ones
    np.testing.assert_array_equal(four, np.asarray(candidate_indices(scores, mask, 5, "sample")))  # fixed key
    np.testing.assert_array_equal(np.asarray(candidate_indices(scores, mask, 2, "overlap")), [3, 2])
    with pytest.raises(ValueError, match="candidate_by"):
        candidate_indices(scores, mask, 2, "best")
