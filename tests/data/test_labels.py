"""Labels on a hand-built pair with a known answer, and make_batch labels vs brute-force oracles on a real pair."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gmonet_jax.config import get_config
from gmonet_jax.data import labels as lab
from gmonet_jax.data.loader import make_batch
from gmonet_jax.data.sources import NpzPairSource
from gmonet_jax.geometry import apply_transform, inverse_transform, make_transform, random_rotation


def _line(xs):
    return np.stack([np.asarray(xs, np.float64), np.zeros(len(xs)), np.zeros(len(xs))], 1)


def test_hand_built_pair():
    """ref fine points at x = 0..9, src fine points at x = 3..12 (in the ref frame), 1 m apart."""
    rng = np.random.default_rng(0)
    t = make_transform(random_rotation(rng), rng.normal(size=3))
    ref = _line(range(10))
    src_in_ref = _line(range(3, 13))
    src = apply_transform(src_in_ref, inverse_transform(t))  # src in its own frame
    # overlap ratio: src x = 3..9 have a ref partner -> 7 / 10
    assert lab.overlap_ratio(src, ref, t, 0.5) == pytest.approx(0.7)
    assert lab.overlap_ratio(src, ref, np.eye(4), 0.5) < 0.7
    moved = apply_transform(src, t)
    ref_ov, src_ov = lab.fine_overlap_labels(ref, moved, 0.5)
    np.testing.assert_array_equal(ref_ov, np.arange(10) >= 3)
    np.testing.assert_array_equal(src_ov, np.arange(10) <= 6)
    # superpoints: ref at x = 2, 7 -> patches {0..4}, {5..9}; src at x = 5, 10 -> {3..7}, {8..12}
    ref_sp, src_sp = _line([2, 7]), _line([5, 10])
    rp = lab.superpoint_patches(ref, ref_sp, k=6)
    sp = lab.superpoint_patches(src_in_ref, src_sp, k=6)
    # sorted by distance to the superpoint, padded with the shadow index 10
    assert set(rp[0][rp[0] < 10]) == {0, 1, 2, 3, 4} and rp[0][0] == 2 and rp[0][5] == 10
    assert set(rp[1][rp[1] < 10]) == {5, 6, 7, 8, 9}
    assert set(sp[0][sp[0] < 10]) == {0, 1, 2, 3, 4} and set(sp[1][sp[1] < 10]) == {5, 6, 7, 8, 9}
    pairs, ov = lab.patch_overlap(ref, moved, rp, sp, radius=0.5)
    got = {tuple(p): o for p, o in zip(pairs.tolist(), ov, strict=True)}
    # (ref patch 0 = x 0..4, src patch 0 = x 3..7): 2/5 on each side -> 0.4; (1, 0): x 5..7 -> 0.6; (1, 1): 0.4
    assert got.keys() == {(0, 0), (1, 0), (1, 1)}
    assert got[(0, 0)] == pytest.approx(0.4) and got[(1, 0)] == pytest.approx(0.6)
    assert got[(1, 1)] == pytest.approx(0.4)
    # truncated patches (k = 3: the 3 nearest assigned points) change the sizes: ref patch 0 = {1, 2, 3}
    rp3 = lab.superpoint_patches(ref, ref_sp, k=3)
    assert set(rp3[0]) == {1, 2, 3}
    corr = lab.fine_correspondences(ref, moved, 0.5)
    assert {tuple(c) for c in corr.tolist()} == {(x, x - 3) for x in range(3, 10)}


def _brute_patch_overlap(ref_f, src_f_in_ref, rp, sp, radius):
    """Explicit loop over every superpoint pair on the full fine distance matrix (the oracle)."""
    m, n = len(ref_f), len(src_f_in_ref)
    close = np.linalg.norm(ref_f[:, None] - src_f_in_ref[None], axis=-1) < radius  # (m, n)
    out = np.zeros((len(rp), len(sp)))
    for i in range(len(rp)):
        P = rp[i][rp[i] < m]
        rows = close[P]
        for j in range(len(sp)):
            Q = sp[j][sp[j] < n]
            if len(P) and len(Q):
                sub = rows[:, Q]
                out[i, j] = 0.5 * (sub.any(1).mean() + sub.any(0).mean())
    return out


def test_make_batch_labels_vs_oracle(real_3dmatch):
    cfg = get_config("cpu_demo").data.replace(point_limit=3000)
    sample = NpzPairSource(real_3dmatch)[0]
    b = make_batch(sample, cfg, training=True, seed=0, epoch=0)
    f, c = cfg.fine_level, cfg.num_stages - 1
    m, n = b.lengths[:, f]
    ref_f, src_f = b.points[f][0, :m].astype(np.float64), b.points[f][1, :n].astype(np.float64)
    t = b.transform.astype(np.float64)
    moved = apply_transform(src_f, t)
    # fine overlap: nearest partner within overlap_radius, zeros on padding
    d_ref, _ = cKDTree(moved).query(ref_f)
    d_src, _ = cKDTree(ref_f).query(moved)
    np.testing.assert_array_equal(b.fine_overlap[0, :m], (d_ref < cfg.overlap_radius).astype(np.float32))
    np.testing.assert_array_equal(b.fine_overlap[1, :n], (d_src < cfg.overlap_radius).astype(np.float32))
    assert not b.fine_overlap[:, max(m, n):].any()
    # patches: each fine point's nearest superpoint, shadow padding
    mc, nc = b.lengths[:, c]
    _, owner = cKDTree(b.points[c][0, :mc]).query(ref_f)
    for j in range(mc):
        members = b.patches[0, j][b.patches[0, j] < m]
        assert (owner[members] == j).all()
        assert len(members) == min(cfg.patch_k, (owner == j).sum())
    assert (b.patches[0, mc:] == m).all() and (b.patches[1, nc:] == n).all()
    # dense patch overlap == brute force over every superpoint pair
    want = _brute_patch_overlap(ref_f, moved, b.patches[0, :mc], b.patches[1, :nc], cfg.matching_radius)
    np.testing.assert_allclose(b.patch_overlap[:mc, :nc], want, atol=1e-6)
    assert not b.patch_overlap[mc:].any() and not b.patch_overlap[:, nc:].any()
    assert (b.patch_overlap > cfg.positive_overlap).sum() > 10
    # correspondences: real rows within the matching radius, padding rows are (m, n)
    k = b.corr_mask.sum()
    assert k > 100
    cr = b.corr[:k]
    assert (np.linalg.norm(ref_f[cr[:, 0]] - moved[cr[:, 1]], axis=1) < cfg.matching_radius).all()
    assert (b.corr[k:] == [m, n]).all() and not b.corr_mask[k:].any()
    total = len(lab.fine_correspondences(ref_f, moved, cfg.matching_radius))
    assert k == min(total, cfg.max_correspondences)


def test_close_pairs_grid_and_kdtree_vs_brute_force():
    """The numba cell-list path and the cKDTree path give every pair closer than r, sorted by (i, j)."""
    rng = np.random.default_rng(3)
    a = rng.random((700, 3)) * [1.0, 0.6, 0.3]
    b = np.concatenate([rng.random((500, 3)) * [1.0, 0.6, 0.3], a[:20]])  # exact duplicates: distance 0
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    wi, wj = np.nonzero(d < 0.07)  # row-major: sorted by (i, j)
    grid = lab.close_pairs(a, b, 0.07)
    tree = lab.close_pairs(a, b, 0.07, ref_tree=cKDTree(a))
    for i, j, dist in (grid, tree):
        np.testing.assert_array_equal(i, wi)
        np.testing.assert_array_equal(j, wj)
        np.testing.assert_allclose(dist, d[wi, wj], atol=1e-12)
    from gmonet_jax.data._grid_search import grid_close_pairs

    for f in (1, 2, 3):  # query cells of 1, 2, 3 support cells a side
        i, j, d2 = grid_close_pairs(a, b, 0.07, cell_factor=f)
        np.testing.assert_array_equal(i, wi)
        np.testing.assert_array_equal(j, wj)
    # a large query set split over two threads: the same pairs in the same order
    from concurrent.futures import ThreadPoolExecutor

    big = rng.random((9000, 3)) * [2.0, 1.0, 0.3]
    single = lab.close_pairs(big, b, 0.07)
    with ThreadPoolExecutor(1) as pool:
        split = lab.close_pairs(big, b, 0.07, executor=pool)
    assert len(single[0]) > 1000
    for x, y in zip(single, split, strict=True):
        np.testing.assert_array_equal(x, y)
    # a spread-out support (grid too large) falls back to the KD-tree; empty inputs
    far = np.concatenate([b, b[:5] + 1e5])
    i, j, _ = lab.close_pairs(a, far, 0.07)
    np.testing.assert_array_equal(i, wi) and np.testing.assert_array_equal(j, wj)
    assert all(len(x) == 0 for x in lab.close_pairs(a[:0], b, 0.07))


def _brute_patches(fine, coarse, k):
    """Per superpoint, a Python loop over its assigned fine points sorted by (distance, index) (the oracle)."""
    d = np.linalg.norm(fine[:, None].astype(np.float64) - coarse[None].astype(np.float64), axis=-1)
    owner = d.argmin(1)  # first minimum: the smaller superpoint index on ties
    out = np.full((len(coarse), k), len(fine), np.int64)
    for j in range(len(coarse)):
        members = [i for i in range(len(fine)) if owner[i] == j]
        members.sort(key=lambda i: (d[i, j], i))
        out[j, : min(k, len(members))] = members[:k]
    return out


def test_superpoint_patches_grid_bound_and_numpy_paths_agree_with_the_oracle(monkeypatch):
    from gmonet_jax.data import pyramid as P

    cfg = get_config("test").data.replace(voxel_size=0.05, neighbor_limits=(10, 12, 14))
    rng = np.random.default_rng(8)
    pyr = P.build_pyramid((rng.random((3000, 3)) * [1.5, 1.0, 0.3]).astype(np.float32), cfg)
    fine, coarse = pyr.points[0], pyr.points[2]
    want = _brute_patches(fine, coarse, 7)
    bound = P.nearest_bound(cfg, 0, 2)
    assert np.linalg.norm(fine[:, None] - coarse[None], axis=-1).min(1).max() <= bound
    np.testing.assert_array_equal(lab.superpoint_patches(fine, coarse, 7, nearest_bound=bound), want)
    # a bound that misses most points: the KD-tree answers for them, same patches
    np.testing.assert_array_equal(lab.superpoint_patches(fine, coarse, 7, nearest_bound=0.2 * bound), want)
    np.testing.assert_array_equal(lab.superpoint_patches(fine, coarse, 7), want)
    monkeypatch.setattr(lab, "_patch_table", None)  # the numpy (lexsort) path
    np.testing.assert_array_equal(lab.superpoint_patches(fine, coarse, 7), want)


def test_patch_overlap_compiled_and_numpy_paths_agree(monkeypatch):
    rng = np.random.default_rng(9)
    ref, src = rng.random((400, 3)), rng.random((350, 3))
    rp = lab.superpoint_patches(ref, ref[::20], 12)
    sp = lab.superpoint_patches(src, src[::25], 12)  # k below some patch sizes: points in no patch
    pi, qj, _ = lab.close_pairs(ref, src, 0.08)
    shuffle = rng.permutation(len(pi))  # the pairs in any order
    got = lab.patch_overlap_from_pairs(pi[shuffle], qj[shuffle], rp, sp, len(ref), len(src))  # dense table
    monkeypatch.setattr(lab, "_dense_pair_incidences", None)
    by_sort = lab.patch_overlap_from_pairs(pi, qj, rp, sp, len(ref), len(src))  # compiled sort by pair
    monkeypatch.setattr(lab, "_pair_incidences", None)
    want = lab.patch_overlap_from_pairs(pi, qj, rp, sp, len(ref), len(src))  # numpy
    for other in (by_sort, got):
        np.testing.assert_array_equal(other[0], want[0])
        np.testing.assert_allclose(other[1], want[1], rtol=1e-12)
    dense = np.zeros((len(rp), len(sp)))
    dense[got[0][:, 0], got[0][:, 1]] = got[1]
    np.testing.assert_allclose(dense, _brute_patch_overlap(ref, src, rp, sp, 0.08), atol=1e-12)
