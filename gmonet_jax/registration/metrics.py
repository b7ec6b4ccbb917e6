"""Benchmark metrics (reference-notes section 3; paper Sec. IV-B).

* 3DMatch / 3DLoMatch Registration Recall with the gt.info criterion: residual ``T_gt^-1 T_est``,
  ``e = [t, q_xyz]`` (translation and vector part of its unit quaternion, w >= 0),
  ``error = e^T Info e / Info[0, 0]``, success when ``error < 0.2**2``. Only non-consecutive fragment pairs
  (``src_id > ref_id + 1``) count. RR is averaged per scene, then over scenes; the pair-weighted mean is also given.
* RRE (degrees) and RTE (m) averaged over successful pairs.
* Inlier Ratio: fraction of correspondences whose residual under the GT transform is below 0.1 m; Feature
  Matching Recall: fraction of pairs with IR > 0.05; both per scene, then averaged.
* KITTI: success when RRE < 5 deg and RTE < 2 m.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gmonet_jax.data.sources import read_gt_info
from gmonet_jax.geometry import (
    apply_transform,
    inverse_transform,
    relative_rotation_error,
    relative_translation_error,
    rotation_to_quaternion,
)

# ----------------------------------------------------------------------------------------------- gt.info files


class GtInfoMissingError(KeyError):
    """A pair has no entry in its gt.info file (or the file is absent)."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0])


class GtInfoLookup:
    """Lazy ``root/<benchmark>/<scene>/gt.info`` reader: ``lookup(benchmark, scene, ref_id, src_id)``.

    Files are parsed with :func:`gmonet_jax.data.sources.read_gt_info` (i = ref fragment, j = src fragment).
    """

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root is not None else None
        self._cache: dict[Path, dict[tuple[int, int], np.ndarray]] = {}

    def path(self, benchmark: str, scene: str) -> Path | None:
        return None if self.root is None else self.root / benchmark / scene / "gt.info"

    def lookup(self, benchmark: str, scene: str, ref_id: int, src_id: int) -> np.ndarray:
        path = self.path(benchmark, scene)
        if path is None:
            raise GtInfoMissingError(f"no gt.info root given: cannot evaluate pair {scene} ({ref_id}, {src_id})")
        if path not in self._cache:
            if not path.is_file():
                raise GtInfoMissingError(f"{path} does not exist: no gt.info for pair {scene} ({ref_id}, {src_id})")
            self._cache[path] = read_gt_info(path)
        table = self._cache[path]
        if (ref_id, src_id) not in table:
            raise GtInfoMissingError(f"{path}: no entry for pair ({ref_id}, {src_id}) of scene {scene}")
        info = table[(ref_id, src_id)]
        if not np.all(np.isfinite(info)) or info[0, 0] <= 0:
            raise ValueError(f"{path}: gt.info entry ({ref_id}, {src_id}) is not finite with Info[0, 0] > 0")
        return info


# ----------------------------------------------------------------------------------------------- per pair


def gt_info_error(est: np.ndarray, gt: np.ndarray, info: np.ndarray) -> float:
    """The 3DMatch benchmark error ``e^T Info e / Info[0, 0]`` with ``e = [t, q_xyz]`` of ``T_gt^-1 T_est``."""
    residual = inverse_transform(np.asarray(gt, np.float64)) @ np.asarray(est, np.float64)
    q = rotation_to_quaternion(residual[:3, :3])  # (w, x, y, z), w >= 0
    e = np.concatenate([residual[:3, 3], q[1:]])
    return float(e @ info @ e / info[0, 0])


def correspondence_rmse(est: np.ndarray, gt: np.ndarray, points: np.ndarray) -> float:
    """RMSE (m) between ``points`` moved by the estimate and by the GT (the quantity gt.info approximates)."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        raise ValueError("correspondence_rmse: no points")
    d = apply_transform(p, np.asarray(est, np.float64)) - apply_transform(p, np.asarray(gt, np.float64))
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def inlier_ratio(src_corr: np.ndarray, ref_corr: np.ndarray, gt: np.ndarray, threshold: float = 0.1) -> float:
    """Fraction of correspondences (src_corr[k] <-> ref_corr[k], (K, 3) each) with residual < threshold under GT.

    Returns 0.0 for an empty correspondence set.
    """
    src_corr, ref_corr = np.asarray(src_corr, np.float64), np.asarray(ref_corr, np.float64)
    if src_corr.shape != ref_corr.shape:
        raise ValueError(f"inlier_ratio: shapes differ {src_corr.shape} vs {ref_corr.shape}")
    if len(src_corr) == 0:
        return 0.0
    res = np.linalg.norm(apply_transform(src_corr, np.asarray(gt, np.float64)) - ref_corr, axis=1)
    return float(np.mean(res < threshold))


def is_consecutive(ref_id: int, src_id: int) -> bool:
    """3DMatch RR skips pairs of adjacent fragments (``src_id <= ref_id + 1``)."""
    return int(src_id) <= int(ref_id) + 1


def kitti_success(est: np.ndarray, gt: np.ndarray, rre_deg: float = 5.0, rte_m: float = 2.0) -> bool:
    """KITTI registration success: RRE < 5 deg and RTE < 2 m."""
    rre = relative_rotation_error(est[:3, :3], gt[:3, :3])
    rte = relative_translation_error(est[:3, 3], gt[:3, 3])
    return bool(rre < rre_deg and rte < rte_m)


@dataclass(frozen=True)
class PairResult:
    """One registration of one pair (one sample count, one seed)."""

    scene: str
    ref_id: int
    src_id: int
    success: bool
    counted: bool  # enters RR (non-consecutive 3DMatch pair / every KITTI pair)
    rre: float
    rte: float
    inlier_ratio: float
    criterion: str  # "gt.info" | "rmse" | "kitti"
    error: float  # gt.info error (m^2), RMSE (m) or nan for KITTI
    ransac_found: bool = True  # False: no RANSAC hypothesis passed the checkers (identity returned)
    transform: tuple = ()  # the estimated (4, 4) transform src -> ref, as nested tuples (JSON: lists)
    # the acceptance test (registration.acceptance; the same for every estimator): would the estimate be reported
    # as a registration, and why not; fitness of the full source cloud at the protocol's distance
    found: bool = True
    failure: str | None = None
    fitness: float = float("nan")
    agreeing: int = -1  # putative matches within the protocol's distance under the estimate
    agree_ratio: float = float("nan")  # their share of all putative matches
    agree_spread: float = float("nan")  # their source points' smallest / largest principal spread


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def summarize(results: Iterable[PairResult], fmr_threshold: float = 0.05) -> dict[str, float]:
    """Aggregate pair results: RR per scene then averaged (``RR``) and pair-weighted (``RR_pairs``) over the
    counted pairs; RRE/RTE over counted successes; IR and FMR per scene then averaged, over all pairs; the
    acceptance test's ``found_rate`` (counted pairs) and ``false_found_rate`` (reported registrations that fail the
    benchmark's criterion)."""
    results = list(results)
    by_scene: dict[str, list[PairResult]] = defaultdict(list)
    for r in results:
        by_scene[r.scene].append(r)
    counted = [r for r in results if r.counted]
    rr_scene = [_mean([float(r.success) for r in rs if r.counted]) for rs in by_scene.values()
                if any(r.counted for r in rs)]
    ok = [r for r in counted if r.success]
    ir_scene = [_mean([r.inlier_ratio for r in rs]) for rs in by_scene.values()]
    fmr_scene = [_mean([float(r.inlier_ratio > fmr_threshold) for r in rs]) for rs in by_scene.values()]
    found = [r for r in counted if r.found]
    return {
        "found_rate": _mean([float(r.found) for r in counted]),  # counted pairs reported as registered
        # of those, the share that is wrong (a reported registration that fails the benchmark's criterion)
        "false_found_rate": _mean([float(not r.success) for r in found]),
        "RR": _mean(rr_scene),
        "RR_pairs": _mean([float(r.success) for r in counted]),
        "RRE": _mean([r.rre for r in ok]),
        "RTE": _mean([r.rte for r in ok]),
        "IR": _mean(ir_scene),
        "FMR": _mean(fmr_scene),
        "pairs": len(results),
        "counted_pairs": len(counted),
        "successes": len(ok),
        "scenes": len(by_scene),
    }
