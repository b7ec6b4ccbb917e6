"""FPFH descriptor errors and the scale / voxel sanity checks of `register`."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.registration.fpfh import compute_fpfh
from gmonet_jax.registration.units import (
    STATISTICS_POINTS,
    drop_far_outliers,
    robust_extent,
    scale_mismatch,
    statistics_sample,
    voxel_problems,
)

from .conftest import room_points


def test_fpfh_shapes_and_errors():
    pts = room_points(np.random.default_rng(0), 3000)
    down, feats = compute_fpfh(pts, 0.05)
    assert down.shape[1] == 3 and feats.shape == (len(down), 33) and np.all(np.isfinite(feats))
    bad = pts.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="cloud X: 1 points have NaN"):
        compute_fpfh(bad, 0.05, name="cloud X")
    with pytest.raises(ValueError, match=r"only \d points left after 10.0 m voxel"):
        compute_fpfh(pts, 10.0)
    with pytest.raises(ValueError, match="voxel size must be positive"):
        compute_fpfh(pts, 0.0)


def test_scale_checks():
    pts = room_points(np.random.default_rng(1), 3000).astype(np.float64)
    assert robust_extent(pts) == pytest.approx(np.linalg.norm(np.percentile(pts, 99, 0) - np.percentile(pts, 1, 0)))
    assert scale_mismatch(pts, pts * 1.5) is None
    assert scale_mismatch(pts * 1000, pts) == pytest.approx(1e-3)
    assert scale_mismatch(pts, pts * 100) == pytest.approx(100.0)
    assert voxel_problems(pts, 0.025, "a") == []
    (msg,) = voxel_problems(pts * 1000, 0.025, "a")
    assert "millimetres" in msg
    assert "too large" in voxel_problems(pts, 1.0, "a")[0]


def test_centroid_normals_make_fpfh_rotation_invariant_stock_ones_do_not():
    """Open3D's normal signs depend on the frame, so turning a cloud changes many FPFH descriptors; with the
    normals turned towards the centroid they are the same (points 9 cm apart on the walls, floor and a box of a
    room: no two share a 5 cm voxel under any rotation, so the downsampled points are the points themselves)."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    g = np.arange(0.0, 2.0, 0.09)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    zero = np.zeros_like(u)
    box = np.arange(0.6, 1.2, 0.09)
    bu, bv = (a.ravel() for a in np.meshgrid(box, box))
    pts = np.concatenate([np.stack([u, v, zero], 1), np.stack([u, zero - 0.3, v + 0.1], 1),
                          np.stack([zero - 0.3, u, v + 0.1], 1), np.stack([bu, bv, bv * 0 + 0.5], 1)])
    rot = Rotation.from_euler("zyx", [70, 40, 20], degrees=True).as_matrix()
    changed = {}
    for normals in ("stock", "centroid"):
        down, feats = compute_fpfh(pts, 0.05, normals=normals)
        down_r, feats_r = compute_fpfh(pts @ rot.T, 0.05, normals=normals)
        assert len(down) == len(down_r) == len(pts)
        dist, idx = cKDTree(down_r).query(down @ rot.T)
        assert dist.max() < 1e-6
        changed[normals] = float(np.mean(np.abs(feats - feats_r[idx]).max(1) > 1.0))
    assert changed["centroid"] < 0.02 and changed["stock"] > 0.2, changed
    with pytest.raises(ValueError, match="normals must be one of"):
        compute_fpfh(pts, 0.05, normals="up")


def test_large_clouds_take_their_statistics_on_a_strided_sample_with_the_same_answers():
    """Over STATISTICS_POINTS points the median and percentiles are read on every k-th point: the outliers
    dropped and the extent are those of the statistics on every point (written out here)."""
    rng = np.random.default_rng(2)
    pts = rng.uniform(-3, 3, size=(3 * STATISTICS_POINTS + 17, 3)) * [1.0, 2.0, 0.5]
    far = rng.choice(len(pts), 40, replace=False)
    pts[far] *= 1e6  # stray points, as a scanner's
    sample = statistics_sample(pts)
    assert len(sample) <= STATISTICS_POINTS and np.shares_memory(sample, pts)
    assert statistics_sample(pts[:1000]) is pts[:1000].base or len(statistics_sample(pts[:1000])) == 1000
    d = np.linalg.norm(pts - np.median(pts, 0), axis=1)
    want = pts[d <= 100 * np.percentile(d, 99)]
    kept, message = drop_far_outliers(pts, "scan")
    assert np.array_equal(kept, want) and len(kept) == len(pts) - 40 and "dropped 40" in message
    full = np.linalg.norm(np.percentile(kept, 99, 0) - np.percentile(kept, 1, 0))
    assert robust_extent(kept) == pytest.approx(full, rel=0.01)
