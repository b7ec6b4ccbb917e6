"""Evaluation driver: any feature provider -> an estimator (``registration.estimators``: sampling -> JAX matching ->
Open3D RANSAC, or LGR on the device) -> the acceptance test -> benchmark metrics.

The provider is a ``describe_fn(sample: PairSample) -> Description`` (numpy arrays):
``(ref_points (M, 3), ref_feats (M, D), ref_scores (M,), src_points (N, 3), src_feats (N, D), src_scores (N,))``
where the points are the ones the features belong to (e.g. the network's fine level or the FPFH voxel grid), in
each cloud's own frame, and the scores are the sampling weights (GMONet: matching x overlap score; FPFH: ones).
FPFH (:class:`gmonet_jax.registration.fpfh.FPFHDescriber`) and the network go through the same path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from gmonet_jax import distributed
from gmonet_jax.config import EvalConfig
from gmonet_jax.data.batch import PairSample
from gmonet_jax.geometry import apply_transform, relative_rotation_error, relative_translation_error
from gmonet_jax.registration import metrics
from gmonet_jax.registration.acceptance import Acceptance, judge
from gmonet_jax.registration.estimators import (
    ALL_POINTS,
    Described,
    DescribeFn,
    Description,
    Estimator,
    Registration,
    Timing,
    check_description,
    lgr_registration,
    make_estimator,
    register_description,
)
from gmonet_jax.registration.ransac import RansacSettings, alignment_fitness
from gmonet_jax.registration.sampling import interest_scores, matching_scores

# Description, Registration, register_description, ...: at home in registration.estimators, importable from here
__all__ = ["ALL_POINTS", "BENCHMARKS_3DMATCH", "DescribeFn", "Description", "EvalReport", "Registration", "Timing",
           "check_description", "counted_pair", "evaluate", "lgr_registration", "network_description", "pair_label",
           "register_description", "samples_label"]

BENCHMARKS_3DMATCH = ("3DMatch", "3DLoMatch")


def network_description(ref_points: np.ndarray, ref_feats: np.ndarray, ref_overlap: np.ndarray,
                        src_points: np.ndarray, src_feats: np.ndarray, src_overlap: np.ndarray) -> Description:
    """Build a :class:`Description` from the network's fine-level outputs (numpy, padding already removed).

    The sampling weight is the paper's (Sec. IV-B): matching score (best normalised inner product with the
    other cloud's features, in [0, 1]) x predicted overlap score.
    """

    ref_scores = interest_scores(ref_overlap, matching_scores(ref_feats, src_feats))
    src_scores = interest_scores(src_overlap, matching_scores(src_feats, ref_feats))
    return Description(np.asarray(ref_points), np.asarray(ref_feats), ref_scores,
                       np.asarray(src_points), np.asarray(src_feats), src_scores)


def pair_label(sample: PairSample | dict) -> str:
    """A readable pair name from a sample or its meta dict: the file path, else ``scene (ref i, src j)``."""
    m = sample if isinstance(sample, dict) else sample.meta
    if m.get("path"):
        return str(m["path"])
    return f"{m.get('scene', '?')} (ref {m.get('ref_id', '?')}, src {m.get('src_id', '?')})"


def _overlap_points(sample: PairSample, radius: float) -> np.ndarray:
    """Source points with a reference point within ``radius`` under the GT (all src points if none)."""
    moved = apply_transform(sample.src.astype(np.float64), sample.transform)
    dist, _ = cKDTree(sample.ref).query(moved, distance_upper_bound=radius)
    pts = sample.src[np.isfinite(dist)]
    return pts if len(pts) else sample.src


def counted_pair(meta: Mapping[str, Any], criterion: str = "3dmatch") -> bool:
    """Whether a pair (its metadata: ``sample.meta`` or ``source.describe(i)``) enters RR: under the 3DMatch
    protocol a pair of consecutive fragments of a 3DMatch / 3DLoMatch benchmark does not; every other pair does."""
    if criterion == "3dmatch" and any(b in str(meta.get("benchmark", "")) for b in BENCHMARKS_3DMATCH):
        return not metrics.is_consecutive(meta["ref_id"], meta["src_id"])
    return True


def samples_label(num: int) -> str:
    """"all" for :data:`ALL_POINTS`, else the count."""
    return "all" if num == ALL_POINTS else str(num)


@dataclass
class EvalReport:
    """All pair results plus the aggregates; ``to_json()`` gives the documented layout."""

    benchmark: str
    features: str
    samples: tuple[int, ...]
    seeds: tuple[int, ...]
    pair_names: list[str]
    records: dict[tuple[int, int], list[metrics.PairResult]]  # (samples, seed) -> results
    timing: dict[int, Timing]
    describe_time: float
    missing_info: list[str] = field(default_factory=list)
    fmr_threshold: float = 0.05
    estimator: str = "ransac"
    describe_times: list[float] = field(default_factory=list)  # seconds per pair
    estimator_times: list[float] = field(default_factory=list)  # seconds per registration

    def summary(self, num: int) -> dict[str, Any]:
        per_seed = [metrics.summarize(self.records[(num, s)], self.fmr_threshold) for s in self.seeds]
        out: dict[str, Any] = {}
        for key in ("RR", "RR_pairs", "RRE", "RTE", "IR", "FMR", "found_rate", "false_found_rate"):
            vals = np.array([p[key] for p in per_seed], dtype=np.float64)
            out[key] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else float("nan")
            out[f"{key}_std"] = float(np.nanstd(vals)) if np.sum(np.isfinite(vals)) > 1 else 0.0
        out["per_seed"] = per_seed
        return out

    def write_est_logs(self, folder, num_samples: int, seed: int, fragments: dict[str, int] | None = None) -> list:
        """The estimated transforms of one sample count and seed as the benchmark's ``<folder>/<scene>/est.log``
        (the format of gt.log: ``ref_id src_id n_fragments`` then the 4x4 transform src -> ref), readable by the
        official evaluation scripts and by ``gmonet_jax.data.sources.read_gt_log``. ``fragments``: the
        fragment count per scene (default: the largest id seen + 1). Returns the files written."""

        by_scene: dict[str, list] = {}
        for r in self.records[(num_samples, seed)]:
            by_scene.setdefault(r.scene or "unknown", []).append(r)
        written = []
        for scene, rows in sorted(by_scene.items()):
            n = (fragments or {}).get(scene, 1 + max(max(r.ref_id, r.src_id) for r in rows))
            lines = []
            for r in rows:
                lines.append(f"{r.ref_id}\t{r.src_id}\t{n}")
                lines += ["\t".join(f"{v:.17g}" for v in row) for row in r.transform]
            path = Path(folder) / scene / "est.log"
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text("\n".join(lines) + "\n")
            except OSError as e:  # a write error (a full disk) carries no file name of its own
                raise OSError(e.errno, e.strerror, str(path)) from None
            written.append(path)
        return written

    def to_json(self) -> dict[str, Any]:
        results = {samples_label(n): self.summary(n) for n in self.samples}
        top = results[samples_label(max(self.samples))]
        n_pairs = len(self.pair_names)
        return {
            "benchmark": self.benchmark,
            "features": self.features,
            "pairs": n_pairs,
            "pair_names": self.pair_names,
            "counted_pairs": top["per_seed"][0]["counted_pairs"],
            "seeds": list(self.seeds),
            "results": results,
            "FMR": top["FMR"],
            "IR": top["IR"],
            "IR_FMR_samples": "all" if max(self.samples) == ALL_POINTS else max(self.samples),
            "estimator": self.estimator,
            "pairs_without_gt_info": self.missing_info,
            "per_pair": [
                {"pair": self.pair_names[k], "samples": n, "seed": s, **asdict(r)}
                for (n, s), rs in self.records.items() for k, r in enumerate(rs)
            ],
            "timing_per_pair_s": {
                "describe": self.describe_time / max(n_pairs, 1),
                **{samples_label(n): self.timing[n].per_call() for n in self.samples},
            },
            "timing": {  # medians, whichever estimator ran
                "describe_s_per_pair": _median(self.describe_times),
                "estimator_s_per_pair": _median(self.estimator_times),
            },
        }

    def table(self) -> str:
        """The paper's Table I layout (RR / RRE / RTE per sample count) plus IR and FMR."""
        cols = [samples_label(n) for n in self.samples]
        rows = [("RR (%)", "RR", 100.0), ("RR pair-weighted (%)", "RR_pairs", 100.0), ("RRE (deg)", "RRE", 1.0),
                ("RTE (m)", "RTE", 1.0), ("IR (%)", "IR", 100.0), ("FMR (%)", "FMR", 100.0),
                ("found (%)", "found_rate", 100.0), ("wrong of found (%)", "false_found_rate", 100.0)]
        s = {samples_label(n): self.summary(n) for n in self.samples}
        head = (f"{self.benchmark} | features {self.features} | {len(self.pair_names)} pairs | "
                f"seeds {list(self.seeds)} | estimator {self.estimator}")
        lines = [head, f"{'# samples':<22}" + "".join(f"{c:>10}" for c in cols)]
        for label, key, scale in rows:
            lines.append(f"{label:<22}" + "".join(f"{s[c][key] * scale:>10.2f}" for c in cols))
        return "\n".join(lines)


def evaluate(
    samples: Sequence[PairSample] | Any,
    describe_fn: DescribeFn,
    eval_cfg: EvalConfig | None = None,
    *,
    benchmark: str = "3DMatch",
    gt_info: metrics.GtInfoLookup | None = None,
    seeds: Sequence[int] = (0,),
    criterion: str = "3dmatch",
    on_missing_info: str = "error",
    features_name: str = "custom",
    progress: bool = True,
    settings: RansacSettings | None = None,
    estimator: str | None = None,
    split: tuple[int, int] | None = None,
) -> EvalReport:
    """Run the N-sample protocol on ``samples`` for every ``eval_cfg.samples`` count and seed (RANSAC), or
    local-to-global registration on every pair once (``estimator="lgr"``).

    Args:
      samples: the pairs (``meta`` needs scene, ref_id, src_id): a list of PairSample or a source object
        (``len``, ``[i]``, ``describe(i)`` - e.g. ``NpzPairSource``), read one pair at a time.
      describe_fn: feature provider, ``sample -> Description`` (see module docstring).
      eval_cfg: sample counts, RANSAC and metric thresholds.
      benchmark: "3DMatch" / "3DLoMatch" (gt.info folder) or a free label for other data.
      gt_info: where gt.info files are looked up (criterion "3dmatch"). Pairs whose ``meta`` has a
        ``rotation_seed`` (:class:`gmonet_jax.data.sources.RotatedSource`) are judged by the correspondence RMSE
        instead: their gt.info belongs to the unturned fragment.
      seeds: repetitions; each seed changes the interest-point sampling and RANSAC.
      criterion: "3dmatch" (gt.info, RMSE fallback) or "kitti" (RRE < 5 deg, RTE < 2 m).
      on_missing_info: "error" raises :class:`GtInfoMissingError` naming the file and pair; "rmse" judges such a
        pair by the correspondence RMSE over its GT-overlapping source points (< ``rr_threshold``) and lists it.
      features_name: label stored in the report.
      settings: RANSAC settings (default: from ``eval_cfg``).
      estimator: "ransac" or "lgr" (default ``eval_cfg.estimator``; ``registration.estimators.make_estimator``).
        "lgr" needs a describer with a ``register_lgr(sample, eval_cfg) -> (Registration, describe_s,
        estimator_s)`` method (the network's, :class:`gmonet_jax.inference.NetworkDescriber`); it samples nothing
        and is deterministic, so it is reported once, under the sample count "all" (:data:`ALL_POINTS`) and seed
        0. Pairs go to it in chunks of ``eval_cfg.lgr_chunk`` through the describer's
        ``register_lgr_chunk(samples, eval_cfg)`` where it has one (every network call of the chunk, then LGR on
        each: LGR's seconds are then its own).
      split: (index, count): register only the pairs k with k % count == index and gather every process's
        results, so each process returns the whole report (default: this process of JAX's multi-process
        runtime - one process registers everything). Every random choice depends on (seed, k, samples) only, so
        the report does not depend on the split (the timings aside).
    """
    if criterion not in ("3dmatch", "kitti"):
        raise ValueError(f"criterion must be '3dmatch' or 'kitti', got {criterion!r}")
    if on_missing_info not in ("error", "rmse"):
        raise ValueError(f"on_missing_info must be 'error' or 'rmse', got {on_missing_info!r}")
    if not isinstance(samples, Sequence) and not hasattr(samples, "describe"):
        samples = list(samples)
    if len(samples) == 0:
        raise ValueError("no pairs to evaluate")
    eval_cfg = eval_cfg or EvalConfig()
    est = make_estimator(estimator or eval_cfg.estimator, eval_cfg, settings)
    est.check(describe_fn)
    settings = settings or RansacSettings.from_eval(eval_cfg)  # its distance is the acceptance test's, for both
    nums, seeds = est.counts, est.seeds(seeds)
    names, infos, missing = _resolve_gt_info(samples, criterion, benchmark, gt_info, on_missing_info)
    index, count = split if split is not None else (distributed.process_index(), distributed.process_count())
    mine = [k for k in range(len(infos)) if k % count == index]
    timing = {n: Timing() for n in nums}
    bar = _progress(len(mine) * len(seeds) * len(nums), progress, desc=f"{benchmark} {features_name}")
    protocol = _Protocol(eval_cfg, criterion, Acceptance.from_eval(eval_cfg, settings.distance), nums, seeds)
    results: list[tuple[int, int, int, metrics.PairResult]] = []  # (pair, samples, seed, result)
    times: list[tuple[int, float, list[float]]] = []  # (pair, describe s, estimator s per registration)
    for start in range(0, len(mine), est.chunk):
        ks = mine[start:start + est.chunk]
        chunk = [samples[k] for k in ks]  # loaded once, here (a source object reads its files lazily)
        for k, sample in zip(ks, chunk, strict=True):
            for name, pts in (("src", sample.src), ("ref", sample.ref)):
                if not np.all(np.isfinite(pts)):
                    raise ValueError(f"{names[k]}: {name} cloud has NaN/Inf coordinates")
        described = est.describe(describe_fn, chunk, [names[k] for k in ks])
        for k, sample, pair in zip(ks, chunk, described, strict=True):
            if k == mine[0]:  # compile outside the timing
                est.warm_up(pair)
            rows, estimator_s = _evaluate_pair(_Pair(k, sample, infos[k]), pair, est, protocol, timing,
                                               on_result=lambda: bar.update(1))
            results += rows
            times.append((k, pair.describe_s, estimator_s))
    bar.close()
    results, times = _gather_results(results, times, timing, count)
    records: dict[tuple[int, int], list[metrics.PairResult]] = {(n, s): [] for n in nums for s in seeds}
    for _, num, seed, r in results:
        records[(num, seed)].append(r)
    describe_times = [d_s for _, d_s, _ in times]
    estimator_times = [e for _, _, e_s in times for e in e_s]
    return EvalReport(benchmark, features_name, nums, seeds, names, records, timing, sum(describe_times), missing,
                      eval_cfg.fmr_threshold, est.name, describe_times, estimator_times)


def _resolve_gt_info(samples, criterion: str, benchmark: str, gt_info, on_missing_info: str):
    """(pair labels, gt.info matrix or None per pair, labels of the pairs without one) - resolved up front, so a
    missing entry fails before any RANSAC time is spent."""
    names, infos, missing = [], [], []
    for k in range(len(samples)):
        meta = _meta(samples, k)
        label = pair_label(meta)
        names.append(label)
        info = None
        # a turned pair (data.sources.RotatedSource) is judged by RMSE: gt.info belongs to the unturned fragment
        if criterion == "3dmatch" and "rotation_seed" not in meta:
            try:
                info = (gt_info or metrics.GtInfoLookup(None)).lookup(
                    benchmark, str(meta["scene"]), int(meta["ref_id"]), int(meta["src_id"]))
            except metrics.GtInfoMissingError as e:
                if on_missing_info == "error":
                    raise metrics.GtInfoMissingError(f"{label}: {e} (use on_missing_info='rmse' / --missing-gt-info "
                                                     "rmse to judge such pairs by correspondence RMSE)") from None
                missing.append(label)
        infos.append(info)
    return names, infos, missing


class _Pair(NamedTuple):
    """One pair of the evaluation: its index ``k`` among all pairs, the sample, its gt.info matrix (None: none)."""

    k: int
    sample: PairSample
    info: np.ndarray | None


class _Protocol(NamedTuple):
    """How every pair is registered and judged: the settings, the criterion ("3dmatch" | "kitti"), the acceptance
    test, the sample counts and the seeds."""

    eval_cfg: EvalConfig
    criterion: str
    acceptance: Acceptance
    nums: tuple[int, ...]
    seeds: tuple[int, ...]


def _evaluate_pair(pair: _Pair, described: Described, estimator: Estimator, protocol: _Protocol,
                   timing: dict[int, Timing], on_result) -> tuple[list, list[float]]:
    """Register a described pair for every sample count and seed of ``protocol`` (an estimator without sampling:
    once) and judge each estimate; returns its (k, samples, seed, PairResult) rows and the estimator's seconds per
    registration. ``on_result()`` after each."""
    k, sample, info = pair
    eval_cfg, criterion, acceptance = protocol.eval_cfg, protocol.criterion, protocol.acceptance
    gt = np.asarray(sample.transform, np.float64)
    counted = counted_pair(sample.meta, criterion)
    rmse_fallback = criterion == "3dmatch" and info is None
    overlap_pts = _overlap_points(sample, eval_cfg.rmse_overlap_radius) if rmse_fallback else None
    rows, estimator_s = [], []
    for num in protocol.nums:
        for seed in protocol.seeds:
            pair_seed = np.random.SeedSequence([seed, k, num]).generate_state(1)[0]
            estimate = estimator(described, num, int(pair_seed), timing[num])
            estimator_s.append(estimate.seconds)
            reg = estimate.registration
            est = reg.ransac.transform
            fitness, rmse = alignment_fitness(sample.src, sample.ref, est, acceptance.distance)
            verdict = judge(est, reg.src_corr, reg.ref_corr, fitness, rmse, acceptance, hypothesis=reg.ransac.found,
                            rivals=reg.rivals)
            if criterion == "kitti":
                ok, err, crit = metrics.kitti_success(est, gt), float("nan"), "kitti"
            elif info is not None:
                err = metrics.gt_info_error(est, gt, info)
                ok, crit = err < eval_cfg.rr_threshold**2, "gt.info"
            else:
                err = metrics.correspondence_rmse(est, gt, overlap_pts)
                ok, crit = err < eval_cfg.rr_threshold, "rmse"
            rows.append((k, num, seed, metrics.PairResult(
                scene=str(sample.meta.get("scene", "")), ref_id=int(sample.meta.get("ref_id", -1)),
                src_id=int(sample.meta.get("src_id", -1)), success=bool(ok), counted=counted,
                rre=relative_rotation_error(est[:3, :3], gt[:3, :3]),
                rte=relative_translation_error(est[:3, 3], gt[:3, 3]),
                inlier_ratio=metrics.inlier_ratio(reg.src_corr, reg.ref_corr, gt, eval_cfg.inlier_threshold),
                criterion=crit, error=float(err), ransac_found=reg.ransac.found,
                transform=tuple(tuple(float(v) for v in row) for row in np.asarray(est, np.float64)),
                found=verdict.found, failure=verdict.failure, fitness=float(fitness), agreeing=verdict.num_inliers,
                agree_ratio=verdict.inlier_ratio, agree_spread=verdict.spread)))
            on_result()
    return rows, estimator_s


def _gather_results(results: list, times: list, timing: dict[int, Timing], count: int) -> tuple[list, list]:
    """Every process's (pair, samples, seed, PairResult) rows and per-pair times, in pair order; the stage
    timings of ``timing`` summed over the processes (in place)."""
    if count > 1:
        payload = {"results": [(k, n, s, asdict(r)) for k, n, s, r in results], "times": times,
                   "timing": {str(n): asdict(t) for n, t in timing.items()}}
        parts = distributed.gather_objects(payload)
        results = [(k, n, s, metrics.PairResult(**{**r, "transform": tuple(tuple(row) for row in r["transform"])}))
                   for part in parts for k, n, s, r in part["results"]]
        times = [tuple(t) for part in parts for t in part["times"]]
        for n, t in timing.items():
            for f in asdict(t):
                setattr(t, f, sum(part["timing"][str(n)][f] for part in parts))
    return sorted(results, key=lambda x: x[0]), sorted(times, key=lambda x: x[0])  # stable: per-pair order kept


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def _meta(samples, k: int) -> dict:
    """Pair metadata without loading the clouds when ``samples`` is a source with ``describe(i)``."""
    describe = getattr(samples, "describe", None)
    return dict(describe(k)) if callable(describe) else samples[k].meta


def _progress(total: int, enabled: bool, desc: str):

    return tqdm(total=total, disable=not enabled, desc=desc, unit="run")
