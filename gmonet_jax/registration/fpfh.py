"""FPFH baseline descriptors (Open3D), the first feature provider of the evaluation harness.

Standard recipe: voxel downsampling, normals from a hybrid radius search (2 x voxel, 30 neighbours), FPFH with
radius 5 x voxel and 100 neighbours. Scores are all ones, so interest-point sampling is uniform.

Normals keep Open3D's signs by default (``normals="stock"``, the standard baseline), which depend on the
coordinate frame: turning a fragment flips about half of them, which is why FPFH loses under rotation.
``normals="centroid"`` turns each normal towards the cloud's centroid: rotation-equivariant, but it costs the
near-aligned pairs much of their recall (docs/interpretation.md, "Rotated evaluation").
"""

from __future__ import annotations

import numpy as np

from gmonet_jax.data.batch import PairSample
from gmonet_jax.registration.evaluate import Description

NORMALS = ("stock", "centroid")


def compute_fpfh(points: np.ndarray, voxel: float = 0.025, name: str = "points", normals: str = "stock"
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points -> (downsampled points (M, 3) float64, FPFH features (M, 33) float32); ``normals``: the
    sign rule of the normals (module docstring).

    Raises ValueError naming ``name`` for NaN coordinates, a non-positive voxel, or fewer than 3 points left.
    """
    import open3d as o3d  # lazy: slow import

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3) points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: {int((~np.isfinite(p).all(axis=1)).sum())} points have NaN/Inf coordinates")
    if not voxel > 0:
        raise ValueError(f"voxel size must be positive, got {voxel}")
    if normals not in NORMALS:
        raise ValueError(f"normals must be one of {NORMALS}, got {normals!r}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
    if len(pcd.points) < 3:
        raise ValueError(f"{name}: only {len(pcd.points)} points left after {voxel} m voxel downsampling "
                         f"(from {len(p)}); check the units and the FPFH voxel")
    reg = o3d.pipelines.registration
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
    if normals == "centroid":
        pcd.orient_normals_towards_camera_location(np.asarray(pcd.points).mean(0))
    feat = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))
    return np.asarray(pcd.points).copy(), np.asarray(feat.data, dtype=np.float32).T.copy()


class FPFHDescriber:
    """``describe_fn`` for the evaluation harness: FPFH on both clouds, unit scores."""

    name = "fpfh"

    def __init__(self, voxel: float = 0.025, normals: str = "stock"):
        if normals not in NORMALS:
            raise ValueError(f"normals must be one of {NORMALS}, got {normals!r}")
        self.voxel, self.normals = float(voxel), normals

    def __call__(self, sample: PairSample):

        ref_pts, ref_feats = compute_fpfh(sample.ref, self.voxel, name=f"{_label(sample)} ref",
                                          normals=self.normals)
        src_pts, src_feats = compute_fpfh(sample.src, self.voxel, name=f"{_label(sample)} src",
                                          normals=self.normals)
        return Description(ref_pts, ref_feats, np.ones(len(ref_pts)), src_pts, src_feats, np.ones(len(src_pts)))


def _label(sample: PairSample) -> str:
    m = sample.meta
    return str(m.get("path") or f"{m.get('scene', '?')} ({m.get('ref_id', '?')}, {m.get('src_id', '?')})")
