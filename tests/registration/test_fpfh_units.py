"""FPFH descriptor errors and the scale / voxel sanity checks of `register`."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.registration.fpfh import compute_fpfh
from gmonet_jax.registration.units import robust_extent, scale_mismatch, voxel_problems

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
