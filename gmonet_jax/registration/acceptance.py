"""When an estimate counts as a registration: one judgement for every estimator.

RANSAC and LGR each return their best transform together with the putative matches it came from. Whether that
transform is *reported* as a registration (``found``) is decided here, by the same three criteria for both, at
the protocol's distance (``eval.ransac_distance``: 5 cm for 3DMatch, 30 cm for KITTI), never at an estimator's
own internal radius:

1. at least ``min_inliers`` putative matches agree with it (residual below the distance);
2. those agreeing matches are at least ``min_inlier_ratio`` of all putative matches (the estimator's matches:
   RANSAC's sampled feature matches, LGR's fine correspondences) - a few agreeing matches among hundreds are
   what a wrong transform finds by chance;
3. the agreeing matches span three dimensions: the smallest principal spread of their source points is at least
   ``min_spread`` of the largest (square root of the eigenvalue ratio). Matches that agree only on one plane fix
   no rigid transform - any slide or turn in the plane, or a mirror image of the scan through it, agrees as
   well - and a wrong transform of an indoor scan readily lines up one wall or the floor;
4. at least ``min_fitness`` of the source cloud lies within the distance of the target after it;
5. no rival explains the matches about as well (:func:`contest`, RANSAC on the same matches with
   ``contest_iterations``): neither the best *mirror-image* transform (a reflection and a motion: a mirrored
   copy of a scan, or a nearly symmetric room, is explained by it better than by any motion) with at least
   ``max_mirror_support`` times the estimate's agreeing matches, nor the best motion among the matches that do not
   agree with the estimate, far from it, with at least ``max_rival_support`` times as many - a wrong estimate of
   a low-overlap pair is one chance consensus among several, a right one stands out.

The thresholds are ``EvalConfig.min_inliers / min_inlier_ratio / min_fitness`` (the values and why:
docs/interpretation.md, "Acceptance"). :func:`judge` is used by ``gmonet_jax.register`` (``found``), the
``register`` command (exit 3, no ``--out``) and the evaluation JSON (per pair ``found`` / ``failure``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["Acceptance", "Contest", "Verdict", "contest", "judge", "principal_spread"]


@dataclass(frozen=True)
class Acceptance:
    """The thresholds of :func:`judge`; ``distance`` in the clouds' unit (metres)."""

    distance: float
    min_inliers: int = 10
    min_inlier_ratio: float = 0.002
    min_spread: float = 0.1
    min_fitness: float = 0.05
    max_mirror_support: float = 0.8
    max_rival_support: float = 0.8
    contest_iterations: int = 20000  # 0: no contest (criterion 5 off)

    @classmethod
    def from_eval(cls, eval_cfg, distance: float | None = None, **overrides) -> Acceptance:
        """The protocol's thresholds of ``eval_cfg`` (``distance``: default ``eval_cfg.ransac_distance``);
        ``overrides`` that are None keep the config's value."""
        values = dict(distance=eval_cfg.ransac_distance if distance is None else distance,
                      min_inliers=eval_cfg.min_inliers, min_inlier_ratio=eval_cfg.min_inlier_ratio,
                      min_spread=eval_cfg.min_spread, min_fitness=eval_cfg.min_fitness,
                      max_mirror_support=eval_cfg.max_mirror_support, max_rival_support=eval_cfg.max_rival_support,
                      contest_iterations=eval_cfg.contest_iterations)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


class Verdict(NamedTuple):
    """What :func:`judge` decided. ``agree``: (K,) bool over the putative matches."""

    found: bool
    failure: str | None
    num_inliers: int
    num_matches: int
    inlier_ratio: float
    spread: float
    fitness: float
    inlier_rmse: float
    agree: np.ndarray


def judge(transform: np.ndarray, src_corr: np.ndarray, ref_corr: np.ndarray, fitness: float, inlier_rmse: float,
          acceptance: Acceptance, *, hypothesis: bool = True, no_hypothesis: str = "the estimator found no hypothesis",
          rivals=()) -> Verdict:
    """Judge ``transform`` (4, 4, src -> ref) by the criteria of the module docstring.

    Args:
      transform: the estimate.
      src_corr, ref_corr: (K, 3) the putative matches the estimator was given.
      fitness, inlier_rmse: the full clouds' evaluation at ``acceptance.distance`` (``ransac.alignment_fitness``).
      acceptance: the thresholds.
      hypothesis: False when the estimator returned no hypothesis at all (``no_hypothesis`` is then the failure).
      rivals: transforms the estimator found far from its estimate, for criterion 5 (:func:`contest`).
    """
    src = np.asarray(src_corr, np.float64).reshape(-1, 3)
    ref = np.asarray(ref_corr, np.float64).reshape(-1, 3)
    t = np.asarray(transform, np.float64)
    agree = np.linalg.norm(src @ t[:3, :3].T + t[:3, 3] - ref, axis=1) < acceptance.distance
    count, total = int(agree.sum()), len(src)
    ratio = count / total if total else 0.0
    spread = principal_spread(src[agree])
    d = f"{acceptance.distance:g}"
    if not hypothesis:
        failure = no_hypothesis
    elif not np.all(np.isfinite(t)):
        failure = "the estimate is not finite"
    elif count < acceptance.min_inliers:
        failure = (f"only {count} of {total} matches agree with the best hypothesis within {d} "
                   f"(min_inliers {acceptance.min_inliers})")
    elif ratio < acceptance.min_inlier_ratio:
        failure = (f"only {100 * ratio:.1f}% of the matches ({count} of {total}) agree with the best hypothesis within "
                   f"{d} (min_inlier_ratio {acceptance.min_inlier_ratio:g})")
    elif spread < acceptance.min_spread:
        failure = (f"the {count} agreeing matches lie on one plane (spread {spread:.3f} < min_spread "
                   f"{acceptance.min_spread:g}): they do not fix a rigid transform")
    elif not fitness >= acceptance.min_fitness:
        failure = (f"only {100 * fitness:.1f}% of the source lies within {d} of the target after it "
                   f"(min_fitness {acceptance.min_fitness:g})")
    else:
        failure = None
        if acceptance.contest_iterations > 0:
            rival_test = contest(src, ref, agree, t, acceptance.distance, acceptance.contest_iterations, rivals=rivals)
            if rival_test.mirror >= acceptance.max_mirror_support * count:
                failure = (f"a mirror image of the source explains the matches as well ({rival_test.mirror} agree "
                           f"with it, {count} with the estimate; max_mirror_support "
                           f"{acceptance.max_mirror_support:g}): "
                           "a mirrored scan, or a scene too symmetric to tell")
            elif rival_test.rival_far and rival_test.rival >= acceptance.max_rival_support * count:
                failure = (f"ambiguous: another motion, far from the estimate, explains {rival_test.rival} of the "
                           f"matches against its {count} (max_rival_support {acceptance.max_rival_support:g})")
    return Verdict(failure is None, failure, count, total, float(ratio), spread, float(fitness), float(inlier_rmse),
                   agree)


class Contest(NamedTuple):
    """The rivals of an estimate among its matches (:func:`contest`): agreeing-match counts and transforms."""

    mirror: int  # matches agreeing with the best mirror-image transform
    mirror_transform: np.ndarray  # (4, 4) improper: it maps the *reflected* source (x -> -x) onto the target
    rival: int  # matches agreeing with the best motion found among the estimate's non-agreeing matches
    rival_transform: np.ndarray
    rival_far: bool  # whether that motion is far from the estimate (so it is a real rival, not the same answer)


#: a rival motion is "far" when it turns the matches' source centroid's neighbourhood by more than this (degrees)
#: or moves the centroid by more than this many distances
RIVAL_DEGREES, RIVAL_DISTANCES = 10.0, 3.0


def _consensus(src: np.ndarray, ref: np.ndarray, distance: float, iterations: int, seed: int) -> tuple[int, np.ndarray]:
    from gmonet_jax.registration.ransac import RansacSettings, ransac_correspondences

    if len(src) < 3:
        return 0, np.eye(4)
    idx = np.arange(len(src))
    res = ransac_correspondences(src, ref, np.stack([idx, idx], 1),
                                 RansacSettings(distance=distance, iterations=iterations), seed=seed)
    return (res.num_inliers if res.found else 0), res.transform


def contest(src_corr: np.ndarray, ref_corr: np.ndarray, agree: np.ndarray, transform: np.ndarray,
            distance: float, iterations: int = 20000, seed: int = 0, rivals=()) -> Contest:
    """The estimate's two rivals on its own matches: RANSAC (``iterations``, at ``distance``) over the matches
    with the source reflected (the best mirror-image transform), and the best other motion - RANSAC over the
    matches that do not ``agree`` with ``transform``, or one of ``rivals`` (transforms the estimator itself found
    far from its estimate: LGR's best such hypothesis), whichever more matches agree with at ``distance``.
    Args: (K, 3) match coordinates, (K,) bool, (4, 4), a sequence of (4, 4)."""
    src = np.asarray(src_corr, np.float64).reshape(-1, 3)
    ref = np.asarray(ref_corr, np.float64).reshape(-1, 3)
    mirror, mirror_t = _consensus(src * np.array([-1.0, 1.0, 1.0]), ref, distance, iterations, seed)
    rest = ~np.asarray(agree, bool)
    rival, rival_t = _consensus(src[rest], ref[rest], distance, iterations, seed + 1)
    t = np.asarray(transform, np.float64)
    c = src.mean(0) if len(src) else np.zeros(3)

    def is_far(other):
        moved = np.linalg.norm((other[:3, :3] @ c + other[:3, 3]) - (t[:3, :3] @ c + t[:3, 3]))
        angle = np.degrees(np.arccos(np.clip((np.trace(other[:3, :3] @ t[:3, :3].T) - 1.0) / 2.0, -1.0, 1.0)))
        return bool(angle > RIVAL_DEGREES or moved > RIVAL_DISTANCES * distance)

    far = bool(rival > 0 and is_far(rival_t))
    for other in rivals:
        other = np.asarray(other, np.float64)
        n = int(np.sum(np.linalg.norm(src @ other[:3, :3].T + other[:3, 3] - ref, axis=1) < distance))
        if is_far(other) and (n > rival or not far):
            rival, rival_t, far = n, other, True
    return Contest(int(mirror), mirror_t, int(rival), rival_t, far)


def principal_spread(points: np.ndarray) -> float:
    """sqrt(smallest / largest eigenvalue) of the covariance of (K, 3) ``points``: 0 for points on a plane or a
    line, 1 for an isotropic cloud; 0 for fewer than 4 points."""
    if len(points) < 4:
        return 0.0
    centred = points - points.mean(axis=0)
    eig = np.linalg.eigvalsh(centred.T @ centred / len(points))
    return float(np.sqrt(max(eig[0], 0.0) / eig[-1])) if eig[-1] > 0 else 0.0
