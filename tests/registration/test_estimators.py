"""The estimators (registration.estimators): chosen by name in one place, each run as the harness and the API run
it - describe a chunk of pairs, then estimate each at a sample count and seed."""

import dataclasses

import numpy as np
import pytest

from gmonet_jax.arguments import ESTIMATOR_NAMES
from gmonet_jax.config import EvalConfig
from gmonet_jax.data.batch import PairSample
from gmonet_jax.registration import FPFHDescriber
from gmonet_jax.registration.estimators import (
    ALL_POINTS,
    ESTIMATORS,
    Described,
    Estimate,
    Estimator,
    LGREstimator,
    RansacEstimator,
    Registration,
    Timing,
    make_estimator,
    register_description,
)
from gmonet_jax.registration.ransac import RansacResult, RansacSettings
from tests.registration.conftest import make_pair
from tests.registration.test_evaluate import perfect_describe

CFG = EvalConfig(samples=(300, 200), ransac_iterations=1000, lgr_chunk=3)
MEMBERS = [name for name in vars(Estimator) if not name.startswith("_")] + list(Estimator.__annotations__) + [
    "__call__"]


def _pair(seed=0):
    src, ref, t = make_pair(seed, n=600)
    return PairSample(src, ref, t, {"scene": "s", "ref_id": 0, "src_id": 1})


def test_one_registry_of_names():
    assert tuple(ESTIMATORS) == ESTIMATOR_NAMES  # the light copy the commands' --help reads
    for name, cls in ESTIMATORS.items():
        est = make_estimator(name, CFG)
        assert type(est) is cls and est.name == name
        assert all(hasattr(est, m) for m in MEMBERS), [m for m in MEMBERS if not hasattr(est, m)]
    with pytest.raises(ValueError, match="estimator must be 'ransac' or 'lgr', got 'icp'"):
        make_estimator("icp", CFG)
    assert [ESTIMATORS[n].needs_network for n in ESTIMATOR_NAMES] == [False, True]


def test_ransac_estimator_is_register_description_at_every_count_and_seed():
    est = make_estimator("ransac", CFG.replace(mutual=True))
    assert est == RansacEstimator(RansacSettings.from_eval(CFG), (300, 200), True) and est.chunk == 1
    assert est.seeds([2, 0]) == (2, 0) and est.counts == (300, 200)
    own = RansacSettings(iterations=500)
    assert make_estimator("ransac", CFG, own).settings is own
    pairs = [_pair(0), _pair(1)]
    described = est.describe(perfect_describe, pairs, ["a", "b"])
    assert [type(d) for d in described] == [Described, Described] and all(d.describe_s >= 0 for d in described)
    est.warm_up(described[0])
    timing = Timing()
    got = est(described[1], 200, 7, timing)
    assert isinstance(got, Estimate) and got.seconds > 0 and timing.calls == 1
    want = register_description(described[1].problem, 200, est.settings, mutual=True, seed=7)
    for a, b in zip(got.registration, want, strict=True):
        if isinstance(a, RansacResult):
            np.testing.assert_array_equal(a.transform, b.transform)
            assert a[1:] == b[1:]
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    src, ref = est.keypoints(described[1], got.registration)
    assert src is described[1].problem.src_points and ref is described[1].problem.ref_points
    assert "1000 iterations" in est.no_hypothesis
    with pytest.raises(ValueError, match="b: describe_fn must return 6 arrays"):
        est.describe(lambda s: (s.ref,), pairs[1:], ["b"])


class _Describer:
    """A network describer stand-in: ``register_lgr`` (and ``register_lgr_chunk`` with ``chunks``) returning a
    fixed registration per pair, recording what it was handed."""

    def __init__(self, chunks: bool):
        self.calls = []
        if chunks:
            self.register_lgr_chunk = lambda samples, ev: [self.register_lgr(s, ev, "chunk") for s in samples]

    def register_lgr(self, sample, eval_cfg, how="pair"):
        self.calls.append((how, eval_cfg))
        reg = Registration(RansacResult(np.eye(4), np.nan, np.nan, 3, 5, True), sample.src[:5].astype(np.float64),
                           sample.ref[:5].astype(np.float64), np.arange(5), np.arange(5))
        return reg, 0.25, 0.5


@pytest.mark.parametrize("chunks", [True, False])
def test_lgr_estimator_hands_the_pairs_to_the_network_describer(chunks):
    est = make_estimator("lgr", CFG)
    assert est == LGREstimator(CFG) and est.chunk == 3 and est.counts == (ALL_POINTS,) and est.seeds((4, 5)) == (0,)
    describer = _Describer(chunks)
    est.check(describer)
    pairs = [_pair(0), _pair(1)]
    described = est.describe(describer, pairs, ["a", "b"])
    assert describer.calls == [("chunk" if chunks else "pair", CFG)] * 2
    est.warm_up(described[0])
    got = est(described[1], ALL_POINTS, 0)
    assert got.seconds == 0.5 and described[1].describe_s == 0.25
    src, ref = est.keypoints(described[1], got.registration)
    np.testing.assert_array_equal(src, pairs[1].src[:5])
    np.testing.assert_array_equal(ref, pairs[1].ref[:5])
    assert src.dtype == np.float32 and "LGR found no" in est.no_hypothesis
    with pytest.raises(ValueError, match="needs the network's outputs on the device"):
        est.check(FPFHDescriber(0.05))


def test_estimators_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        make_estimator("lgr", CFG).eval_cfg = EvalConfig()
