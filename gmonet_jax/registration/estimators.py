"""Estimators: how one pair's features become a transform, chosen by name in one place (:func:`make_estimator`).

An :class:`Estimator` runs in two steps, as the harness (``registration.evaluate``) and ``gmonet_jax.register``
call it: :meth:`~Estimator.describe` a chunk of pairs with the feature provider (-> :class:`Described`), then
call the estimator on each described pair for a sample count and a seed (-> :class:`Estimate`).

* :class:`RansacEstimator` ("ransac", the paper's protocol): any provider's :class:`Description` -> N interest
  points per cloud -> JAX feature matching -> Open3D RANSAC (:func:`register_description`); one estimate per
  sample count and seed.
* :class:`LGREstimator` ("lgr"): local-to-global registration on the device from the network's outputs
  (``registration.device.register_lgr``, ``registration.lgr``), run by the network's describer right after its
  network call; no sampling and deterministic: one estimate per pair, under :data:`ALL_POINTS` and seed 0.

The names are ``gmonet_jax.arguments.ESTIMATOR_NAMES`` too: the commands' ``--help`` and the API's argument check
read them there without loading JAX.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, Protocol

import numpy as np

from gmonet_jax.data.batch import PairSample
from gmonet_jax.registration.matching import feature_correspondences
from gmonet_jax.registration.ransac import RansacResult, RansacSettings, ransac_correspondences
from gmonet_jax.registration.sampling import sample_indices

if TYPE_CHECKING:
    from gmonet_jax.config import EvalConfig

__all__ = ["ALL_POINTS", "ESTIMATORS", "Described", "DescribeFn", "Description", "Estimate", "Estimator",
           "LGREstimator", "RansacEstimator", "Registration", "Timing", "check_description", "lgr_registration",
           "make_estimator", "register_description"]


class Description(NamedTuple):
    """What a feature provider returns for one pair (numpy, each cloud in its own frame)."""

    ref_points: np.ndarray  # (M, 3)
    ref_feats: np.ndarray  # (M, D)
    ref_scores: np.ndarray  # (M,) non-negative sampling weights
    src_points: np.ndarray  # (N, 3)
    src_feats: np.ndarray  # (N, D)
    src_scores: np.ndarray  # (N,)


DescribeFn = Callable[[PairSample], Description | tuple]


def check_description(desc: Description | tuple, label: str) -> Description:
    """Validate a provider's output; errors name the pair and the offending array."""
    if len(desc) != 6:
        raise ValueError(f"{label}: describe_fn must return 6 arrays "
                         f"(ref_points, ref_feats, ref_scores, src_points, src_feats, src_scores), got {len(desc)}")
    d = Description(*(np.asarray(a) for a in desc))
    for side in ("ref", "src"):
        pts, feats, scores = (getattr(d, f"{side}_{k}") for k in ("points", "feats", "scores"))
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"{label}: {side}_points must be a non-empty (N, 3) array, got {pts.shape}")
        if feats.ndim != 2 or len(feats) != len(pts):
            raise ValueError(f"{label}: {side}_feats {feats.shape} does not match {side}_points {pts.shape}")
        if scores.shape != (len(pts),):
            raise ValueError(f"{label}: {side}_scores {scores.shape} must be ({len(pts)},)")
        for name, a in (("points", pts), ("feats", feats), ("scores", scores)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{label}: {side}_{name} contain NaN or Inf")
    if d.ref_feats.shape[1] != d.src_feats.shape[1]:
        raise ValueError(f"{label}: feature dims differ (ref {d.ref_feats.shape[1]}, src {d.src_feats.shape[1]})")
    return d


@dataclass
class Timing:
    """Seconds spent per stage of :func:`register_description`, summed over calls, with the call count."""

    sampling: float = 0.0
    matching: float = 0.0
    ransac: float = 0.0
    calls: int = 0

    def per_call(self) -> dict[str, float]:
        n = max(self.calls, 1)
        return {k: v / n for k, v in asdict(self).items() if k != "calls"}


class Registration(NamedTuple):
    """One estimate of one pair and the putative matches it came from (RANSAC's or LGR's)."""

    ransac: RansacResult  # the estimate (LGR's too, in RANSAC's fields: its fitness and RMSE are NaN)
    src_corr: np.ndarray  # (K, 3) source points of the correspondences
    ref_corr: np.ndarray  # (K, 3)
    src_index: np.ndarray  # (K,) their rows in the description's src_points
    ref_index: np.ndarray  # (K,) rows in ref_points
    rivals: tuple = ()  # (4, 4) transforms the estimator found far from its estimate (LGR: its best such one)


def register_description(desc: Description, num_samples: int | None, settings: RansacSettings, *,
                         mutual: bool, seed: int, timing: Timing | None = None) -> Registration:
    """Sample ``num_samples`` points per cloud (None: keep all), match features in JAX, RANSAC in Open3D."""
    timing = timing if timing is not None else Timing()
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    if num_samples is None:
        ref_idx, src_idx = np.arange(len(desc.ref_points)), np.arange(len(desc.src_points))
    else:
        ref_idx = sample_indices(desc.ref_scores, num_samples, rng)
        src_idx = sample_indices(desc.src_scores, num_samples, rng)
    ref_pts, src_pts = desc.ref_points[ref_idx], desc.src_points[src_idx]
    t1 = time.perf_counter()
    corr = feature_correspondences(desc.src_feats[src_idx], desc.ref_feats[ref_idx], mutual=mutual)
    t2 = time.perf_counter()
    if len(corr) < settings.ransac_n:
        raise ValueError(f"only {len(corr)} correspondences survive (mutual={mutual}); RANSAC needs at least "
                         f"ransac_n = {settings.ransac_n}")
    result = ransac_correspondences(src_pts, ref_pts, corr, settings, seed=int(rng.integers(2**31 - 1)))
    t3 = time.perf_counter()
    timing.sampling += t1 - t0
    timing.matching += t2 - t1
    timing.ransac += t3 - t2
    timing.calls += 1
    return Registration(result, src_pts[corr[:, 0]], ref_pts[corr[:, 1]], src_idx[corr[:, 0]], ref_idx[corr[:, 1]])


def lgr_registration(result, corr) -> Registration:
    """A :class:`Registration` from ``registration.device.register_lgr``'s outputs (numpy: ``LGRResult`` and the
    correspondences of one pair): the correspondences are the weighted fine matches, found = the estimate's
    ``ok``."""
    w = np.asarray(corr.weights).reshape(-1)
    keep = w > 0
    src = np.asarray(corr.src, np.float64).reshape(-1, 3)[keep]
    ref = np.asarray(corr.ref, np.float64).reshape(-1, 3)[keep]
    est = RansacResult(np.asarray(result.transform, np.float64), float("nan"), float("nan"),
                       int(result.num_inliers), int(keep.sum()), bool(result.ok))
    idx = np.arange(len(src))
    rivals = (np.asarray(result.rival, np.float64),) if bool(getattr(result, "rival_ok", False)) else ()
    return Registration(est, src, ref, idx, idx, rivals)


#: the sample count under which an estimator without sampling (LGR: every superpoint match) is reported
ALL_POINTS = 0


class Described(NamedTuple):
    """One pair made ready for an estimator (:meth:`Estimator.describe`)."""

    problem: Any  # RansacEstimator: the pair's Description; LGREstimator: its Estimate, made on the device right
    # after the network call, where the outputs are
    describe_s: float  # seconds of the feature provider (the network: with its batch)


class Estimate(NamedTuple):
    """An estimator's registration of one pair at one sample count and seed, with its own seconds."""

    registration: Registration
    seconds: float


class Estimator(Protocol):
    """What the harness and ``gmonet_jax.register`` need of an estimator (module docstring)."""

    name: str  # "ransac" | "lgr" (EvalConfig.estimator, --estimator): the report's label
    counts: tuple[int, ...]  # the sample counts per cloud the harness registers every pair at
    chunk: int  # pairs the harness hands to one describe
    needs_network: bool  # only the network's describer (its outputs, on the device) can feed it
    timing_key: str  # the name of its seconds in ``RegistrationResult.seconds``
    no_hypothesis: str  # the failure when it found no hypothesis (``acceptance.judge``)

    def seeds(self, seeds: Sequence[int]) -> tuple[int, ...]:
        """The seeds it runs, of the requested ones."""
        ...

    def check(self, describe_fn: DescribeFn) -> None:
        """ValueError when ``describe_fn`` cannot feed it."""
        ...

    def describe(self, describe_fn: DescribeFn, samples: Sequence[PairSample], labels: Sequence[str]
                 ) -> list[Described]:
        """Every pair of ``samples`` described (``labels`` name them in errors)."""
        ...

    def warm_up(self, described: Described) -> None:
        """Compile what its timed calls on pairs like ``described`` would compile."""
        ...

    def __call__(self, described: Described, num_samples: int | None, seed: int, timing: Timing | None = None
                 ) -> Estimate:
        """The estimate of a described pair from ``num_samples`` points per cloud (None: every point), drawn
        with ``seed``; ``timing`` sums the seconds of its stages."""
        ...

    def keypoints(self, described: Described, registration: Registration) -> tuple[np.ndarray, np.ndarray]:
        """(src, ref): the points ``registration.src_index`` / ``ref_index`` count in."""
        ...


@dataclass(frozen=True)
class RansacEstimator:
    """The paper's protocol (Sec. IV-B) on any provider's :class:`Description`: :func:`register_description` at
    every sample count of ``counts`` and every seed (mutual nearest neighbours only with ``mutual``)."""

    settings: RansacSettings
    counts: tuple[int, ...]
    mutual: bool = False
    name: ClassVar[str] = "ransac"
    chunk: ClassVar[int] = 1
    needs_network: ClassVar[bool] = False
    timing_key: ClassVar[str] = "match_ransac"

    @classmethod
    def from_eval(cls, eval_cfg: EvalConfig, settings: RansacSettings | None = None) -> RansacEstimator:
        """``eval_cfg``'s sample counts, mutual filter and RANSAC settings (``settings``: these instead)."""
        if eval_cfg.rotation_search != 1:
            raise ValueError(f"eval.rotation_search = {eval_cfg.rotation_search} needs estimator 'lgr' (the search "
                             "runs the network and LGR on every turned copy); RANSAC has none")
        return cls(settings or RansacSettings.from_eval(eval_cfg), tuple(int(n) for n in eval_cfg.samples),
                   eval_cfg.mutual)

    @property
    def no_hypothesis(self) -> str:
        return (f"RANSAC found no hypothesis passing its checks in {self.settings.iterations} iterations "
                f"(ransac_n {self.settings.ransac_n})")

    def seeds(self, seeds: Sequence[int]) -> tuple[int, ...]:
        return tuple(int(s) for s in seeds)

    def check(self, describe_fn: DescribeFn) -> None:
        """Every provider can feed it (its output is checked pair by pair)."""

    def describe(self, describe_fn: DescribeFn, samples: Sequence[PairSample], labels: Sequence[str]
                 ) -> list[Described]:
        out = []
        for sample, label in zip(samples, labels, strict=True):
            t0 = time.perf_counter()
            desc = check_description(describe_fn(sample), label)
            out.append(Described(desc, time.perf_counter() - t0))
        return out

    def warm_up(self, described: Described) -> None:
        """The matching kernel, compiled for every sample count."""
        for num in self.counts:
            dummy = np.zeros((num, described.problem.src_feats.shape[1]), np.float32)
            feature_correspondences(dummy, dummy, mutual=self.mutual)

    def __call__(self, described: Described, num_samples: int | None, seed: int, timing: Timing | None = None
                 ) -> Estimate:
        t0 = time.perf_counter()
        reg = register_description(described.problem, num_samples, self.settings, mutual=self.mutual, seed=seed,
                                   timing=timing)
        return Estimate(reg, time.perf_counter() - t0)

    def keypoints(self, described: Described, registration: Registration) -> tuple[np.ndarray, np.ndarray]:
        return described.problem.src_points, described.problem.ref_points


@dataclass(frozen=True)
class LGREstimator:
    """Local-to-global registration on the device, run by the network's describer: its ``register_lgr(sample,
    eval_cfg)`` / ``register_lgr_chunk(samples, eval_cfg)`` -> (Registration, describe s, LGR s) per pair
    (``gmonet_jax.inference.NetworkDescriber``: ``registration.device.register_lgr`` with
    ``LGRConfig.from_eval`` of ``eval_cfg`` and its checkpoint's learned settings). The harness hands the pairs
    over ``eval_cfg.lgr_chunk`` at a time (every network call of a chunk before LGR runs on each)."""

    eval_cfg: EvalConfig
    name: ClassVar[str] = "lgr"
    counts: ClassVar[tuple[int, ...]] = (ALL_POINTS,)
    needs_network: ClassVar[bool] = True
    timing_key: ClassVar[str] = "lgr"
    no_hypothesis: ClassVar[str] = "LGR found no superpoint match whose hypothesis explains at least 3 fine matches"

    @classmethod
    def from_eval(cls, eval_cfg: EvalConfig, settings: RansacSettings | None = None) -> LGREstimator:
        """``settings``: RANSAC's, not LGR's business (the acceptance distance is the harness's)."""
        return cls(eval_cfg)

    @property
    def chunk(self) -> int:
        return self.eval_cfg.lgr_chunk

    def seeds(self, seeds: Sequence[int]) -> tuple[int, ...]:
        return (0,)  # deterministic: a seed would repeat the same estimate

    def check(self, describe_fn: DescribeFn) -> None:
        if not callable(getattr(describe_fn, "register_lgr", None)):
            raise ValueError("estimator 'lgr' needs the network's outputs on the device (a describer with "
                             "register_lgr, e.g. gmonet_jax.inference.NetworkDescriber); this feature provider has "
                             "none - use estimator 'ransac'")

    def describe(self, describe_fn: DescribeFn, samples: Sequence[PairSample], labels: Sequence[str]
                 ) -> list[Described]:
        """The describer's ``register_lgr_chunk`` (network calls first, then LGR) where it has one, else its
        ``register_lgr`` pair by pair."""
        many = getattr(describe_fn, "register_lgr_chunk", None)
        if callable(many):
            done = list(many(list(samples), self.eval_cfg))
        else:
            done = [describe_fn.register_lgr(sample, self.eval_cfg) for sample in samples]
        return [Described(Estimate(reg, lgr_s), describe_s) for reg, describe_s, lgr_s in done]

    def warm_up(self, described: Described) -> None:
        """Nothing: the describer's first pair compiles LGR (inside its timing, as ever)."""

    def __call__(self, described: Described, num_samples: int | None, seed: int, timing: Timing | None = None
                 ) -> Estimate:
        return described.problem  # made with the description; no sampling, no seed

    def keypoints(self, described: Described, registration: Registration) -> tuple[np.ndarray, np.ndarray]:
        return registration.src_corr.astype(np.float32), registration.ref_corr.astype(np.float32)


#: the estimators by name (``gmonet_jax.arguments.ESTIMATOR_NAMES`` holds the same names, light)
ESTIMATORS: dict[str, type[RansacEstimator] | type[LGREstimator]] = {
    RansacEstimator.name: RansacEstimator, LGREstimator.name: LGREstimator}


def make_estimator(name: str, eval_cfg: EvalConfig, settings: RansacSettings | None = None) -> Estimator:
    """The estimator ``name`` (``EvalConfig.estimator``, ``--estimator``) with ``eval_cfg``'s settings;
    ``settings``: RANSAC's, instead of ``eval_cfg``'s."""
    if name not in ESTIMATORS:
        raise ValueError(f"estimator must be {' or '.join(map(repr, ESTIMATORS))}, got {name!r}")
    return ESTIMATORS[name].from_eval(eval_cfg, settings)
