"""Pyramid: grid subsampling vs a naive per-voxel loop, radius neighbours vs brute force, sub/upsampling indices,
budget ladder bounds, neighbour-limit calibration."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.config import get_config
from gmonet_jax.data import pyramid as P


def _naive_grid(points, voxel):
    """Per-voxel Python loop (the oracle): voxel = floor((p - origin) / v), origin = floor(min / v) * v."""
    origin = np.floor(points.min(0) / voxel) * voxel
    cells: dict[tuple, list] = {}
    for p in points:
        key = tuple(int(k) for k in np.floor((p - origin) / voxel))
        cells.setdefault(key, []).append(p)
    return np.array([np.mean(v, axis=0) for v in cells.values()])


def _sorted_rows(x):
    x = np.asarray(x, np.float64)
    return x[np.lexsort(x.T[::-1])]


def _brute_neighbors(q, s, r, k):
    d = np.linalg.norm(q[:, None, :].astype(np.float64) - s[None, :, :].astype(np.float64), axis=-1)
    out = np.full((len(q), k), len(s), np.int64)
    for i in range(len(q)):
        idx = np.flatnonzero(d[i] < r)
        idx = idx[np.argsort(d[i, idx], kind="stable")][:k]
        out[i, : len(idx)] = idx
    return out


@pytest.mark.parametrize("voxel", [0.05, 0.13])
def test_grid_subsample_matches_naive_loop(voxel):
    rng = np.random.default_rng(0)
    pts = (rng.random((3000, 3)) * [1.0, 0.7, 0.4] - 0.3).astype(np.float32)
    got = P.grid_subsample(pts, voxel)
    want = _naive_grid(pts.astype(np.float64), voxel)
    assert got.shape == want.shape
    np.testing.assert_allclose(_sorted_rows(got), _sorted_rows(want), atol=1e-6)
    # one output per occupied voxel: no two outputs share a voxel of the same grid
    assert len(P.grid_subsample(got, voxel)) == len(got)


@pytest.mark.parametrize("voxel", [0.01, 0.05, 0.2])
def test_grid_subsample_compiled_path_bit_identical(voxel, monkeypatch):
    """The numba dense-table reduction gives exactly the numpy path's output (keys, order, float32 means),
    including mm-quantised coordinates that sit on voxel boundaries."""
    if P._voxel_means is None:
        pytest.skip("numba missing")
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.random((2000, 3)), np.round(rng.random((2000, 3)), 3)]).astype(np.float32) - 0.3
    got = P.grid_subsample(pts, voxel)
    monkeypatch.setattr(P, "_voxel_means", None)
    want = P.grid_subsample(pts, voxel)
    assert got.dtype == want.dtype == np.float32
    np.testing.assert_array_equal(got, want)


def test_grid_subsample_real_counts_match_reference(real_3dmatch):
    """The reference (GeoTransformer C++) gets 18977/5091/1443/410 ref points on redkitchen 0-1."""
    d = np.load(real_3dmatch / "7-scenes-redkitchen__0__1.npz")
    assert P.level_counts(d["ref"], get_config("3dmatch").data) == (18977, 5091, 1443, 410)


@pytest.mark.parametrize("backend", ["grid", "kdtree"])
@pytest.mark.parametrize("limit", [1, 3, 12, 200])
def test_radius_neighbors_vs_brute_force(limit, backend):
    rng = np.random.default_rng(1)
    s = rng.random((400, 3)).astype(np.float32)
    q = rng.random((150, 3)).astype(np.float32)
    got = P.radius_neighbors(q, s, 0.15, limit, sort=True, backend=backend)
    want = _brute_neighbors(q, s, 0.15, limit)
    assert got.dtype == np.int32 and got.shape == (150, limit)
    np.testing.assert_array_equal(got, want)
    counts = (_brute_neighbors(q, s, 0.15, 400) < 400).sum(1)
    if limit == 3:
        assert (counts > limit).any()  # truncation exercised
    if limit == 200:
        assert (got == 400).any() and ((got < 400).sum(1) == counts).all()  # shadow padding exercised
    # unsorted mode: same set (the `limit` nearest), nearest first
    if backend == "grid":
        uns = P.radius_neighbors(q, s, 0.15, limit, sort=False, backend=backend)
        np.testing.assert_array_equal(uns[:, 0], want[:, 0])
        np.testing.assert_array_equal(np.sort(uns, 1), np.sort(want, 1))
    # an empty query set and a single-point support
    assert P.radius_neighbors(q[:0], s, 0.15, 4, backend=backend).shape == (0, 4)
    np.testing.assert_array_equal(P.radius_neighbors(q[:5], s[:1], 10.0, 3, backend=backend)[:, 1:], 1)


def test_grid_backend_handles_spread_out_and_buffer_overflow():
    rng = np.random.default_rng(5)
    # far-apart clusters: the dense cell table would be huge -> KD-tree fallback, same answer
    s = np.concatenate([rng.random((100, 3)), rng.random((100, 3)) + 1e4]).astype(np.float32)
    np.testing.assert_array_equal(P.radius_neighbors(s, s, 0.2, 8, sort=True, backend="grid"),
                                  _brute_neighbors(s, s, 0.2, 8))
    # a dense blob: more candidates than the kernel's buffer (64 * limit + 64)
    blob = (rng.random((700, 3)) * 0.01).astype(np.float32)
    got = P.radius_neighbors(blob[:20], blob, 1.0, 4, sort=True, backend="grid")
    np.testing.assert_array_equal(got, _brute_neighbors(blob[:20], blob, 1.0, 4))


@pytest.mark.parametrize("limit", [1, 5, 30])
def test_grid_backend_ties_and_queries_outside_the_support(limit):
    # a lattice with shuffled indices: many exactly equal distances, broken by the smaller support index; the
    # queries include lattice points, points between them, and points just and far outside the support's box
    rng = np.random.default_rng(11)
    g = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3)
    s = (0.1 * g[rng.permutation(len(g))]).astype(np.float32)
    q = np.concatenate([s[:40], s[40:80] + 0.05, [[-0.12, 0.2, 0.2], [0.25, 0.25, 0.62], [5.0, 5.0, 5.0],
                                                  [-3.0, 0.0, 0.0]]]).astype(np.float32)
    want = _brute_neighbors(q, s, 0.21, limit)
    np.testing.assert_array_equal(P.radius_neighbors(q, s, 0.21, limit, sort=True, backend="grid"), want)
    uns = P.radius_neighbors(q, s, 0.21, limit, sort=False, backend="grid")
    np.testing.assert_array_equal(uns[:, 0], want[:, 0])
    np.testing.assert_array_equal(np.sort(uns, 1), np.sort(want, 1))
    assert (want[-2:] == len(s)).all()  # far outside: shadow rows
    # every query-cell size (1, 2 or 3 support cells a side) gives the same answer
    from gmonet_jax.data._grid_search import CellGrid

    grid = CellGrid(s, 0.21)
    for f in (1, 2, 3):
        np.testing.assert_array_equal(grid.query(q, 0.21, limit, sort=True, cell_factor=f), want)


def _assert_same_neighbors(got, want, q, s):
    """Same sets of the nearest (up to ties: a barycenter of 2 points is equidistant to both), nearest first."""
    assert got.shape == want.shape
    ext = np.concatenate([s, np.full((1, 3), 1e9, s.dtype)]).astype(np.float64)
    dg = np.linalg.norm(ext[got] - q[:, None].astype(np.float64), axis=-1)
    dw = np.linalg.norm(ext[want] - q[:, None].astype(np.float64), axis=-1)
    np.testing.assert_allclose(np.sort(dg, 1), dw, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(dg[:, 0], dw[:, 0], rtol=1e-6, atol=1e-7)
    mismatch = np.flatnonzero((np.sort(got, 1) != np.sort(want, 1)).any(1))
    assert len(mismatch) <= max(2, len(got) // 100)  # ties only


def test_pyramid_indices_vs_brute_force():
    cfg = get_config("test").data.replace(voxel_size=0.05, neighbor_limits=(10, 12, 14), upsampling_limit=3)
    rng = np.random.default_rng(2)
    pts = (rng.random((1500, 3)) * [1.5, 1.0, 0.2]).astype(np.float32)
    pyr = P.build_pyramid(pts, cfg)
    radii = P.level_radii(cfg)
    assert pyr.lengths[0] == 1500 and pyr.lengths[0] > pyr.lengths[1] > pyr.lengths[2]
    for l in range(cfg.num_stages):
        _assert_same_neighbors(pyr.neighbors[l], _brute_neighbors(
            pyr.points[l], pyr.points[l], radii[l], cfg.neighbor_limits[l]), pyr.points[l], pyr.points[l])
        assert (pyr.neighbors[l][:, 0] == np.arange(pyr.lengths[l])).all()  # the query itself comes first
        if l + 1 < cfg.num_stages:
            _assert_same_neighbors(pyr.subsampling[l], _brute_neighbors(
                pyr.points[l + 1], pyr.points[l], radii[l], cfg.neighbor_limits[l]), pyr.points[l + 1], pyr.points[l])
            up = _brute_neighbors(pyr.points[l], pyr.points[l + 1], 2 * radii[l], 3)
            _assert_same_neighbors(pyr.upsampling[l], up, pyr.points[l], pyr.points[l + 1])
            # every fine point has a coarse point within 2 r (its own voxel's barycenter): no shadow in column 0
            assert (pyr.upsampling[l][:, 0] < pyr.lengths[l + 1]).all()
            np.testing.assert_allclose(P.grid_subsample(pyr.points[l], cfg.voxel_size * 2 ** (l + 1)),
                                       pyr.points[l + 1], atol=1e-6)


def test_nearest_upsampling_with_bound_vs_brute_force():
    """upsampling_limit 1 uses the sqrt(3) x coarse-voxel bound on the nearest distance: same nearest point."""
    cfg = get_config("test").data.replace(voxel_size=0.05, neighbor_limits=(10, 12, 14), upsampling_limit=1)
    rng = np.random.default_rng(7)
    pts = (rng.random((2000, 3)) * [1.5, 1.0, 0.3]).astype(np.float32)
    pyr = P.build_pyramid(pts, cfg)
    for l in range(cfg.num_stages - 1):
        want = _brute_neighbors(pyr.points[l], pyr.points[l + 1], 2 * P.level_radii(cfg)[l], 1)
        _assert_same_neighbors(pyr.upsampling[l], want, pyr.points[l], pyr.points[l + 1])
    with pytest.raises(ValueError, match="only valid for limit == 1"):
        from gmonet_jax.data._grid_search import grid_radius_neighbors

        grid_radius_neighbors(pts, pts, 0.1, 2, nearest_bound=0.05)


def test_bad_pyramid_inputs():
    cfg = get_config("test").data
    with pytest.raises(ValueError, match="at least"):
        P.build_pyramid(np.zeros((2, 3), np.float32), cfg, name="tiny")
    with pytest.raises(ValueError, match="NaN"):
        P.build_pyramid(np.full((10, 3), np.nan, np.float32), cfg)
    with pytest.raises(ValueError, match="neighbor_limits has 2 entries"):
        P.build_pyramid(np.zeros((10, 3), np.float32), cfg.replace(neighbor_limits=(4, 4)))
    with pytest.raises(ValueError, match="voxel_size must be positive"):
        P.grid_subsample(np.zeros((10, 3)), 0.0)


def test_budget_ladder_bounded_and_choose():
    for name in ("3dmatch", "cpu_demo", "test", "kitti"):
        cfg = get_config(name).data
        ladder = P.budget_ladder(cfg)
        assert 1 <= len(ladder) <= 8
        assert all(len(c) == cfg.num_stages and all(b % cfg.budget_multiple == 0 for b in c) for c in ladder)
        assert ladder[-1] == (P._round_up(cfg.point_limit, cfg.budget_multiple),) * cfg.num_stages
        sums = [sum(c) for c in ladder]
        assert sums == sorted(sums)
    cfg = get_config("3dmatch").data
    ladder = P.budget_ladder(cfg)
    assert P.choose_budget([(18977, 5091, 1443, 410), (19082, 5019, 1407, 380)], ladder) == ladder[3]
    # a pair whose deep level overflows a class goes to a bigger class, never fails below the point limit
    assert P.choose_budget([(1000, 1000, 1000, 1000)], ladder) == ladder[4]
    assert P.choose_budget([(cfg.point_limit,) * 4], ladder) == ladder[-1]
    with pytest.raises(ValueError, match="no budget class fits"):
        P.choose_budget([(cfg.point_limit + 1000, 1, 1, 1)], ladder)
    with pytest.raises(ValueError, match="has 2 budgets"):
        P.budget_ladder(cfg.replace(budget_ladder=((10, 10),)))
    need = np.random.default_rng(0).integers(100, 5000, size=(50, 4))
    need = np.sort(need, axis=1)[:, ::-1]
    lad = P.ladder_from_counts(need, cfg, num_classes=6)
    assert len(lad) <= 8 and all(P.choose_budget([n], lad) in lad for n in need)


def test_calibrate_neighbor_limits_is_quantile_of_brute_counts():
    cfg = get_config("test").data.replace(voxel_size=0.05)
    rng = np.random.default_rng(3)
    samples = [((rng.random((600, 3)) * [1, 1, 0.1]).astype(np.float32),
                (rng.random((500, 3)) * [1, 1, 0.1]).astype(np.float32)) for _ in range(3)]
    lim = P.calibrate_neighbor_limits(samples, cfg)
    radii = P.level_radii(cfg)
    for l in range(cfg.num_stages):
        counts = []
        for s in samples:
            for c in s:
                for j in range(1, l + 1):
                    c = P.grid_subsample(c, cfg.voxel_size * 2**j)
                counts.append((_brute_neighbors(c, c, radii[l], len(c)) < len(c)).sum(1))
        assert lim[l] == int(np.ceil(np.quantile(np.concatenate(counts), 0.8)))


def test_calibrated_limits_on_real_pairs_near_reference(real_3dmatch):
    """The reference's 80th-percentile calibration gives [38, 36, 36, 38] on the 3DMatch training set."""
    from gmonet_jax.data.sources import NpzPairSource

    src = NpzPairSource(real_3dmatch)
    lim = P.calibrate_neighbor_limits((src[i] for i in range(0, len(src), 3)), get_config("3dmatch").data)
    assert all(abs(a - b) <= 4 for a, b in zip(lim, (38, 36, 36, 38), strict=True)), lim
