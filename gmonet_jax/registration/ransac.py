"""The Open3D bridge: RANSAC (and optional ICP) with the reference settings. Numpy in, numpy out.

This is the only module that imports open3d for registration (FPFH descriptors live in ``fpfh.py``).
Settings follow reference-notes section 3: point-to-point estimation without scaling, ``ransac_n`` 3, checkers
edge length 0.9 and distance = the inlier distance (0.05 m), 50000 iterations. Open3D >= 0.12 changed
``RANSACConvergenceCriteria(max_iteration, max_validation)`` to ``(max_iteration, confidence)``: the old
``(50000, 1000)`` now reads as confidence 1.0 (never stop early), so the default here is ``(50000, 0.999)``.
KITTI uses distance 0.3 m and ``ransac_n`` 4 (``RansacSettings.kitti()``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gmonet_jax.registration.matching import feature_correspondences


@dataclass(frozen=True)
class RansacSettings:
    distance: float = 0.05  # inlier distance (m), also the distance checker
    ransac_n: int = 3
    iterations: int = 50000
    confidence: float = 0.999
    edge_length: float = 0.9  # edge-length checker similarity (0 disables it)
    icp_distance: float | None = None  # refine with point-to-point ICP at this distance when set
    icp_iterations: int = 50

    @classmethod
    def from_eval(cls, eval_cfg, **overrides) -> RansacSettings:
        """Settings of an :class:`gmonet_jax.config.EvalConfig` (3DMatch or KITTI preset)."""
        base = dict(distance=eval_cfg.ransac_distance, ransac_n=eval_cfg.ransac_n,
                    iterations=eval_cfg.ransac_iterations, confidence=eval_cfg.ransac_confidence)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def kitti(cls, **overrides) -> RansacSettings:
        return cls(**{"distance": 0.3, "ransac_n": 4, **overrides})


class RansacResult(NamedTuple):
    transform: np.ndarray  # (4, 4) float64, src -> ref
    fitness: float  # Open3D: fraction of src points with a ref point within `distance` after alignment
    inlier_rmse: float  # Open3D: RMSE of those nearest-point residuals (m)
    num_inliers: int  # input correspondences whose residual under `transform` is below `distance`
    num_correspondences: int
    found: bool  # False when no hypothesis passed the checkers (Open3D then returns the identity)


def _o3d():
    import open3d as o3d  # lazy: slow import, and only needed here

    return o3d


def _check_cloud(points: np.ndarray, name: str, min_points: int) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3) points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int((~np.isfinite(p).all(axis=1)).sum())
        raise ValueError(f"{name}: {bad} points have NaN/Inf coordinates")
    if len(p) < min_points:
        raise ValueError(f"{name}: {len(p)} points, RANSAC needs at least ransac_n = {min_points}")
    return np.ascontiguousarray(p)


def _cloud(points: np.ndarray):
    o3d = _o3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _pipeline(settings: RansacSettings):
    reg = _o3d().pipelines.registration
    checkers = [reg.CorrespondenceCheckerBasedOnDistance(settings.distance)]
    if settings.edge_length > 0:
        checkers.insert(0, reg.CorrespondenceCheckerBasedOnEdgeLength(settings.edge_length))
    criteria = reg.RANSACConvergenceCriteria(settings.iterations, settings.confidence)
    return reg, reg.TransformationEstimationPointToPoint(False), checkers, criteria


def _finish(src, ref, result, settings: RansacSettings, corr: np.ndarray) -> RansacResult:
    transform = np.asarray(result.transformation, dtype=np.float64).copy()
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    if settings.icp_distance is not None:
        transform = refine_icp(src, ref, transform, settings.icp_distance, settings.icp_iterations)
        fitness, rmse = alignment_fitness(src, ref, transform, settings.distance)
    moved = src[corr[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
    n_in = int(np.sum(np.linalg.norm(moved - ref[corr[:, 1]], axis=1) < settings.distance))
    # Open3D returns exactly the identity when no sampled hypothesis survives the checkers; a real estimate is
    # never bit-exactly the identity.
    found = not np.array_equal(np.asarray(result.transformation), np.eye(4))
    return RansacResult(transform, fitness, rmse, n_in, len(corr), found)


def ransac_correspondences(
    src_points: np.ndarray,
    ref_points: np.ndarray,
    correspondences: np.ndarray,
    settings: RansacSettings = RansacSettings(),
    seed: int = 0,
) -> RansacResult:
    """RANSAC on given correspondences (Open3D ``registration_ransac_based_on_correspondence``).

    Args:
      src_points: (N, 3) source points; ref_points: (M, 3) reference points.
      correspondences: (K, 2) int (src index, ref index), K >= ransac_n.
      settings: :class:`RansacSettings`; seed: Open3D's global random seed for this call.
    Returns:
      :class:`RansacResult` with the src -> ref transform.
    """
    n = settings.ransac_n
    src = _check_cloud(src_points, "src points", n)
    ref = _check_cloud(ref_points, "ref points", n)
    corr = np.asarray(correspondences)
    if corr.ndim != 2 or corr.shape[1] != 2:
        raise ValueError(f"correspondences: expected (K, 2) indices, got shape {corr.shape}")
    if len(corr) < n:
        raise ValueError(f"only {len(corr)} correspondences survive; RANSAC needs at least ransac_n = {n}")
    if corr.min() < 0 or corr[:, 0].max() >= len(src) or corr[:, 1].max() >= len(ref):
        raise ValueError(f"correspondence indices out of range (src {len(src)}, ref {len(ref)} points)")
    o3d = _o3d()
    reg, est, checkers, criteria = _pipeline(settings)
    o3d.utility.random.seed(int(seed))
    s, r = _cloud(src), _cloud(ref)
    result = reg.registration_ransac_based_on_correspondence(
        s, r, o3d.utility.Vector2iVector(np.ascontiguousarray(corr, dtype=np.int32)), settings.distance, est, n,
        checkers, criteria)
    return _finish(src, ref, result, settings, corr)


def ransac_features(
    src_points: np.ndarray,
    ref_points: np.ndarray,
    src_feats: np.ndarray,
    ref_feats: np.ndarray,
    settings: RansacSettings = RansacSettings(),
    mutual: bool = False,
    seed: int = 0,
) -> RansacResult:
    """RANSAC on feature matches found by Open3D itself (``registration_ransac_based_on_feature_matching``).

    The evaluation uses :func:`ransac_correspondences` with correspondences from
    :func:`gmonet_jax.registration.matching.feature_correspondences` (JAX); this variant is for users who
    want Open3D's KD-tree matching end to end.
    """
    n = settings.ransac_n
    src = _check_cloud(src_points, "src points", n)
    ref = _check_cloud(ref_points, "ref points", n)
    sf, rf = np.asarray(src_feats, np.float64), np.asarray(ref_feats, np.float64)
    if sf.shape[0] != len(src) or rf.shape[0] != len(ref) or sf.ndim != 2 or rf.shape[1:] != sf.shape[1:]:
        raise ValueError(f"features {sf.shape}/{rf.shape} do not match points {src.shape}/{ref.shape}")
    if not (np.all(np.isfinite(sf)) and np.all(np.isfinite(rf))):
        raise ValueError("features contain NaN or Inf")
    o3d = _o3d()
    reg, est, checkers, criteria = _pipeline(settings)

    def feature(f):
        out = reg.Feature()
        out.data = np.ascontiguousarray(f.T)
        return out

    o3d.utility.random.seed(int(seed))
    s, r = _cloud(src), _cloud(ref)
    result = reg.registration_ransac_based_on_feature_matching(
        s, r, feature(sf), feature(rf), mutual, settings.distance, est, n, checkers, criteria)

    return _finish(src, ref, result, settings, feature_correspondences(sf, rf, mutual=mutual))


def refine_icp(src_points: np.ndarray, ref_points: np.ndarray, init: np.ndarray, distance: float,
               iterations: int = 50) -> np.ndarray:
    """Point-to-point ICP from ``init`` (src -> ref); returns the refined (4, 4) transform."""
    src = _check_cloud(src_points, "src points", 3)
    ref = _check_cloud(ref_points, "ref points", 3)
    reg = _o3d().pipelines.registration
    result = reg.registration_icp(_cloud(src), _cloud(ref), distance, np.asarray(init, dtype=np.float64),
                                  reg.TransformationEstimationPointToPoint(False),
                                  reg.ICPConvergenceCriteria(max_iteration=iterations))
    return np.asarray(result.transformation, dtype=np.float64).copy()


def alignment_fitness(src_points: np.ndarray, ref_points: np.ndarray, transform: np.ndarray,
                      distance: float) -> tuple[float, float]:
    """Open3D's evaluation of a transform: (fraction of src points with a ref point within ``distance``,
    RMSE of those residuals)."""
    src = _check_cloud(src_points, "src points", 1)
    ref = _check_cloud(ref_points, "ref points", 1)
    reg = _o3d().pipelines.registration
    ev = reg.evaluate_registration(_cloud(src), _cloud(ref), distance, np.asarray(transform, dtype=np.float64))
    return float(ev.fitness), float(ev.inlier_rmse)
