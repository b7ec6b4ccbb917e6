"""The library's entry points: register two point clouds, describe one.

    import gmonet_jax
    result = gmonet_jax.register(source, target)                    # FPFH + RANSAC (no checkpoint)
    result = gmonet_jax.register("a.ply", "b.ply", checkpoint="model.npz", icp=True)
    if result.found:
        moved = source @ result.transformation[:3, :3].T + result.transformation[:3, 3]

``source`` / ``target`` are (N, 3) arrays, ``open3d.geometry.PointCloud`` or ``open3d.t.geometry.PointCloud``, or
paths to any file :func:`gmonet_jax.data.io.load_points` reads. The result uses Open3D's names where Open3D has them
(``transformation`` maps source into target, ``fitness``, ``inlier_rmse``, ``correspondence_set``) and says
``found=False`` with a ``failure`` reason instead of returning a silent identity. Coordinates are handled in float64
and centred before the float32 computation (georeferenced data keep their precision); far outliers are dropped
with a note.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from gmonet_jax._version import __version__
from gmonet_jax.arguments import check_register_arguments
from gmonet_jax.checkpoint import load_params
from gmonet_jax.config import get_config, with_learned_eval
from gmonet_jax.data.batch import PairSample
from gmonet_jax.data.io import check_points, load_points
from gmonet_jax.errors import InputError
from gmonet_jax.inference import NetworkDescriber, check_params_match
from gmonet_jax.registration import RansacSettings, alignment_fitness
from gmonet_jax.registration.acceptance import Acceptance, judge
from gmonet_jax.registration.estimators import ESTIMATORS, make_estimator
from gmonet_jax.registration.ransac import refine_icp
from gmonet_jax.registration.units import (
    common_offset,
    drop_far_outliers,
    robust_extent,
    scale_mismatch,
    uncentre_transform,
    voxel_problems,
)

logger = logging.getLogger(__name__)

#: fewest points per cloud worth registering
MIN_POINTS = 10


@dataclasses.dataclass
class RegistrationResult:
    """What :func:`register` found. ``transformation`` (4, 4) float64 maps source into target (original frame).

    ``fitness`` / ``inlier_rmse``: Open3D's evaluation on the full clouds (fraction of source points with a target
    point within ``distance`` after the transform, and their RMSE). ``correspondence_set`` (K, 2) int: the feature
    matches that agree with the transform, as [source keypoint, target keypoint] rows into ``source_keypoints`` /
    ``target_keypoints`` (the described points, original frame). ``found`` is False when the estimator found no
    hypothesis or the estimate fails the acceptance test (``registration.acceptance``; the same for RANSAC and
    LGR); ``failure`` then says why. ``distance``: the acceptance (protocol) distance. ``seconds``: per stage.
    ``estimator``: "ransac" or "lgr".
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondence_set: np.ndarray
    found: bool
    failure: str | None
    num_correspondences: int
    source_keypoints: np.ndarray
    target_keypoints: np.ndarray
    features: str
    distance: float
    seconds: dict[str, float]
    notes: list[str]
    estimator: str = "ransac"

    @property
    def num_inliers(self) -> int:
        return int(len(self.correspondence_set))

    def to_json(self) -> dict[str, Any]:
        """JSON-ready summary (no point arrays): the transformation, scores, counts, timings, versions."""

        versions = {"gmonet_jax": __version__}
        for mod in ("jax", "numpy", "open3d"):
            try:
                versions[mod] = __import__(mod).__version__
            except Exception:  # noqa: BLE001 - a version is informative only
                versions[mod] = None
        return {"transformation": self.transformation.tolist(), "found": self.found, "failure": self.failure,
                "fitness": self.fitness, "inlier_rmse": self.inlier_rmse, "inliers": self.num_inliers,
                "correspondences": self.num_correspondences, "distance": self.distance, "features": self.features,
                "estimator": self.estimator,
                "seconds": self.seconds, "notes": self.notes, "versions": versions}


@dataclasses.dataclass
class CloudDescription:
    """Per-point output of :func:`describe`: ``points`` (N, 3) float64 (original frame), ``features`` (N, D)
    float32, ``scores`` (N,) sampling weights (FPFH: ones)."""

    points: np.ndarray
    features: np.ndarray
    scores: np.ndarray

    def to_open3d_feature(self):
        """The features as an ``open3d.pipelines.registration.Feature`` (D x N), for Open3D's own RANSAC / FGR."""
        import open3d as o3d  # deferred: slow, optional for the API

        f = o3d.pipelines.registration.Feature()
        f.data = np.ascontiguousarray(self.features.T, dtype=np.float64)
        return f

    def to_open3d_cloud(self):
        import open3d as o3d  # deferred: slow, optional for the API

        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(self.points, np.float64)))


def as_points(cloud: Any, name: str = "cloud") -> np.ndarray:
    """(N, 3) float64 points from an array, an Open3D legacy or tensor point cloud, or a file path; NaN/Inf rows
    dropped (with a warning). Errors name ``name`` and what was given."""

    if isinstance(cloud, str | Path):
        return load_points(cloud, dtype=np.float64)
    mod = type(cloud).__module__ or ""
    if mod.startswith("open3d"):
        if hasattr(cloud, "points") and not hasattr(cloud, "point"):  # open3d.geometry.PointCloud
            pts = np.asarray(cloud.points)
        elif hasattr(cloud, "point"):  # open3d.t.geometry.PointCloud
            if "positions" not in cloud.point:
                raise InputError(f"{name}: the open3d tensor point cloud has no 'positions'")
            pts = cloud.point.positions.numpy()
        else:
            raise InputError(f"{name}: unsupported open3d object {type(cloud).__name__} (give a PointCloud)")
        return check_points(pts, name=name, dtype=np.float64)
    try:
        array = np.asarray(cloud)
    except ValueError as e:  # a ragged nested list: numpy's own message names neither the cloud nor the cause
        raise InputError(f"{name}: not an (N, 3) array - its rows have different lengths ({e})") from None
    if array.ndim == 2 and array.shape[0] in (3, 4) and array.shape[1] > MIN_POINTS:
        raise InputError(f"{name}: got shape {array.shape}, which looks transposed (one row per coordinate); "
                         f"give an (N, 3) array, e.g. {name}.T")
    return check_points(array, name=name, dtype=np.float64)


def _prepare(points: np.ndarray, name: str, notes: list[str]) -> np.ndarray:

    points, message = drop_far_outliers(points, name)
    if message:
        notes.append(message)
        logger.warning(message)
    if len(points) < MIN_POINTS:
        raise InputError(f"{name} has {len(points)} valid point(s); registration needs at least {MIN_POINTS} per cloud")
    return points


#: clouds with more points than this are voxel-downsampled before anything else (:func:`_bounded`)
LARGE_INPUT_POINTS = 500_000


def _bounded(points: np.ndarray, name: str, distance: float, notes: list[str]) -> np.ndarray:
    """A cloud of more than :data:`LARGE_INPUT_POINTS` points voxel-downsampled (one mean point per voxel,
    ``data.pyramid.grid_subsample``) at a fifth of the acceptance ``distance`` - finer than anything the network
    (its input voxel) or the acceptance test resolves - doubling the voxel until at most that many remain, and
    noted, so that time and memory are bounded by the scene, not by the scanner's density."""
    if len(points) <= LARGE_INPUT_POINTS:
        return points
    from gmonet_jax.data.pyramid import grid_subsample

    voxel = distance / 5.0
    down = grid_subsample(points, voxel)
    while len(down) > LARGE_INPUT_POINTS:
        voxel *= 2.0
        down = grid_subsample(down, voxel)
    message = (f"{name}: {len(points):,} points voxel-downsampled at {voxel:.4g} to {len(down):,} (clouds over "
               f"{LARGE_INPUT_POINTS:,} points are, at a fifth of the acceptance distance {distance:g} or coarser)")
    notes.append(message)
    logger.warning(message)
    return down


def _features(checkpoint, voxel: float, preset: str | None):
    """(describe_fn, its name, the config of the protocol and model): FPFH at ``voxel`` with ``preset``'s protocol
    (default 3dmatch) without a checkpoint; else the network, read once, under ``preset`` (it must match) or its
    own stored config."""

    named = preset not in (None, "checkpoint")
    if checkpoint is None:
        from gmonet_jax.registration import FPFHDescriber

        return FPFHDescriber(voxel), "fpfh", get_config(preset if named else "3dmatch")

    params, stored = load_params(checkpoint)
    cfg = get_config(preset) if named else stored
    cfg = cfg.replace(eval=with_learned_eval(cfg.eval, stored.eval))  # learned settings stay the checkpoint's
    check_params_match(params, cfg, source=str(checkpoint))
    return NetworkDescriber(params, cfg), f"gmonet checkpoint {checkpoint}", cfg


def _check_voxel(points: np.ndarray, voxel: float, name: str, notes: list[str]) -> None:
    """FPFH's voxel against the cloud's extent: implausible ones are noted, a grid too fine to build refused."""

    for message in voxel_problems(points, voxel, name):
        notes.append(message)
        logger.warning(message)
    if float(np.ptp(points, axis=0).max()) / voxel > 1e6:
        raise InputError(f"voxel {voxel:g} is too small for {name} (extent {robust_extent(points):.4g}); give the "
                         "voxel in the clouds' unit")


def register(source: Any, target: Any, *, checkpoint: str | Path | None = None, voxel: float = 0.025,
             samples: int | None = None, icp: bool = False, seed: int = 0, preset: str | None = None,
             distance: float | None = None, iterations: int | None = None, ransac_n: int | None = None,
             mutual: bool = False, min_inliers: int | None = None, min_fitness: float | None = None,
             min_inlier_ratio: float | None = None, min_spread: float | None = None,
             ignore_scale_mismatch: bool = False,
             names: tuple[str, str] = ("source", "target"), estimator: str = "ransac",
             rotation_search: int | None = None) -> RegistrationResult:
    """Estimate the rigid transform that maps ``source`` onto ``target``.

    Features: FPFH at ``voxel`` when no ``checkpoint`` is given, else the network (an orbax checkpoint or a
    ``.npz`` export; its stored config is used unless ``preset`` names one it must match). ``samples``: interest
    points per cloud before matching (None: all). RANSAC settings default to the preset's (3DMatch: 5 cm,
    n = 3, 50,000 iterations). ``icp``: point-to-point ICP refinement on the full clouds.
    ``estimator="lgr"``: local-to-global registration on the device (groups of length-consistent fine matches,
    ``eval.lgr_grouping``) instead of sampling + RANSAC (needs a checkpoint; ``samples``, ``mutual`` and the RANSAC
    settings then do not apply; the preset's ``eval.lgr_*`` settings do). ``rotation_search`` (LGR only; None:
    the config's ``eval.rotation_search``, 1 = off): also register the source turned by each of the 24 or 60
    rotations of a cube's / icosahedron's rotation group and keep the estimate with the most LGR inliers - for
    scans in arbitrary frames (that many network calls).

    ``found`` is False (with ``failure``) when the estimator found no hypothesis or its estimate fails the same
    acceptance test whatever the estimator (``registration.acceptance``, at ``distance``, default the preset's
    ``eval.ransac_distance``): fewer than ``min_inliers`` putative matches agree with it, they are under
    ``min_inlier_ratio`` of all matches, they lie on one plane (principal spread under ``min_spread``), or under
    ``min_fitness`` of the source lies on the target after it (None: the config's ``eval.min_*``: 10, 0.002,
    0.1, 0.05; docs/interpretation.md, "Acceptance").
    Raises :class:`InputError` for an argument outside its rule (``gmonet_jax.arguments``, checked before anything
    is read), unusable input (too few points, a unit mismatch between the clouds unless
    ``ignore_scale_mismatch``); ``names`` label the clouds in messages."""

    check_register_arguments(dict(
        voxel=voxel, samples=samples, icp=icp, seed=seed, distance=distance, iterations=iterations,
        ransac_n=ransac_n, mutual=mutual, min_inliers=min_inliers, min_inlier_ratio=min_inlier_ratio,
        min_spread=min_spread, min_fitness=min_fitness, ignore_scale_mismatch=ignore_scale_mismatch,
        estimator=estimator, rotation_search=rotation_search))
    if rotation_search not in (None, 1) and estimator != "lgr":
        raise InputError(f"rotation_search={rotation_search} needs estimator='lgr' (the search runs the network and "
                         f"LGR on every turned copy of the source), got estimator={estimator!r}")
    if ESTIMATORS[estimator].needs_network and checkpoint is None:
        raise InputError(f"estimator {estimator!r} needs a checkpoint (the network's outputs on the device); FPFH "
                         "has none")
    if preset not in (None, "checkpoint"):
        get_config_or_error(preset)
    seconds: dict[str, float] = {}
    notes: list[str] = []
    t0 = time.perf_counter()
    src64 = _prepare(as_points(source, names[0]), names[0], notes)
    ref64 = _prepare(as_points(target, names[1]), names[1], notes)
    factor = scale_mismatch(src64, ref64)
    if factor is not None:
        message = (f"scale mismatch: the source is about {1 / factor:g}x the size of the target (e.g. millimetres "
                   f"vs metres); multiply the source by {factor:g}")
        if not ignore_scale_mismatch:
            raise InputError(message)
        notes.append(message)
        logger.warning(message)
    offset = common_offset(ref64, src64)
    src, ref = (src64 - offset).astype(np.float32), (ref64 - offset).astype(np.float32)
    if checkpoint is None:
        for name, pts in zip(names, (src, ref), strict=True):
            _check_voxel(pts, voxel, name, notes)
    describe_fn, features, cfg = _features(checkpoint, voxel, preset)
    overrides = {k: v for k, v in (("distance", distance), ("iterations", iterations), ("ransac_n", ransac_n))
                 if v is not None}
    settings = RansacSettings.from_eval(cfg.eval, **overrides)
    search = cfg.eval.rotation_search if rotation_search is None or estimator != "lgr" else rotation_search
    try:
        est = make_estimator(estimator, cfg.eval.replace(mutual=mutual, rotation_search=search), settings)
    except ValueError as e:  # a config whose rotation search needs LGR, registered with RANSAC
        raise InputError(f"{e} (give estimator='lgr', or rotation_search=1)") from None
    acceptance = Acceptance.from_eval(cfg.eval, distance, min_inliers=min_inliers,
                                      min_inlier_ratio=min_inlier_ratio, min_spread=min_spread,
                                      min_fitness=min_fitness)
    src, ref = (_bounded(pts, name, acceptance.distance, notes) for name, pts in zip(names, (src, ref), strict=True))
    seconds["load"] = time.perf_counter() - t0
    sample = PairSample(src=src, ref=ref, transform=np.eye(4), meta={"scene": "", "src_id": -1, "ref_id": -1,
                                                                     "path": "source -> target"})
    try:
        est.check(describe_fn)
    except ValueError:
        raise InputError(f"estimator {estimator!r} needs the network's describer; this checkpoint's provider has "
                         "none") from None
    described = est.describe(describe_fn, [sample], ["input clouds"])[0]
    seconds["describe"] = described.describe_s
    estimate = est(described, samples, seed)
    reg, seconds[est.timing_key] = estimate.registration, estimate.seconds
    key_src, key_ref = est.keypoints(described, reg)
    centred = reg.ransac.transform
    t0 = time.perf_counter()
    if icp and reg.ransac.found:
        centred = refine_icp(src, ref, centred, settings.distance)
    fitness, rmse = alignment_fitness(src, ref, centred, acceptance.distance)
    verdict = judge(centred, reg.src_corr, reg.ref_corr, fitness, rmse, acceptance, hypothesis=reg.ransac.found,
                    no_hypothesis=est.no_hypothesis, rivals=reg.rivals)
    seconds["refine_evaluate"] = time.perf_counter() - t0
    corr = np.stack([reg.src_index[verdict.agree], reg.ref_index[verdict.agree]], axis=1).astype(np.int64)
    return RegistrationResult(
        transformation=uncentre_transform(centred, offset), fitness=float(fitness), inlier_rmse=float(rmse),
        correspondence_set=corr, found=verdict.found, failure=verdict.failure,
        num_correspondences=int(len(reg.src_corr)), source_keypoints=key_src.astype(np.float64) + offset,
        target_keypoints=key_ref.astype(np.float64) + offset, features=features,
        distance=float(acceptance.distance), seconds=seconds, notes=notes, estimator=estimator)


def get_config_or_error(preset: str):
    """The named preset, or :class:`InputError` listing the valid names."""
    try:
        return get_config(preset)
    except ValueError as e:
        raise InputError(f"preset: {e}") from None


def describe(cloud: Any, checkpoint: str | Path | None = None, *, voxel: float = 0.025, partner: Any = None,
             preset: str | None = None) -> CloudDescription:
    """Per-point features of ``cloud``: FPFH at ``voxel`` without a checkpoint; with one, the network's fine
    features and sampling scores (matching x overlap). The network's features depend on the other cloud (cross
    attention), so a checkpoint needs ``partner``, the cloud it will be matched with."""
    points = as_points(cloud, "cloud")
    if checkpoint is None:
        from gmonet_jax.registration.fpfh import compute_fpfh

        offset = points.mean(axis=0)
        pts, feats = compute_fpfh((points - offset).astype(np.float32), voxel, name="cloud")
        return CloudDescription(pts.astype(np.float64) + offset, np.asarray(feats, np.float32), np.ones(len(pts)))
    if partner is None:
        raise InputError("describe(..., checkpoint=...): the network's features depend on the cloud they are "
                         "matched with; give partner=the other cloud")

    other = as_points(partner, "partner")
    offset = np.concatenate([points, other]).mean(axis=0)
    describe_fn, _, _ = _features(checkpoint, voxel, preset)
    sample = PairSample(src=(points - offset).astype(np.float32), ref=(other - offset).astype(np.float32),
                        transform=np.eye(4), meta={"scene": "", "src_id": -1, "ref_id": -1, "path": "cloud"})
    desc = describe_fn(sample)
    return CloudDescription(np.asarray(desc.src_points, np.float64) + offset, np.asarray(desc.src_feats, np.float32),
                            np.asarray(desc.src_scores, np.float64))
