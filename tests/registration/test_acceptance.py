"""The acceptance test that decides ``found`` for every estimator (registration.acceptance)."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.config import EvalConfig, get_config
from gmonet_jax.geometry import apply_transform, make_transform, random_rotation
from gmonet_jax.registration.acceptance import Acceptance, judge, principal_spread


def _matches(rng, total: int, agreeing: int, transform: np.ndarray, noise: float = 0.01):
    """``total`` putative matches of which the first ``agreeing`` agree with ``transform`` to ``noise``."""
    src = rng.uniform(-2, 2, (total, 3))
    ref = rng.uniform(-2, 2, (total, 3))
    ref[:agreeing] = apply_transform(src[:agreeing], transform) + rng.normal(0, noise, (agreeing, 3))
    return src, ref


def test_judge_accepts_a_well_supported_estimate():
    rng = np.random.default_rng(0)
    t = make_transform(random_rotation(rng), rng.uniform(-1, 1, 3))
    src, ref = _matches(rng, 500, 200, t)
    v = judge(t, src, ref, 0.4, 0.02, Acceptance(0.05))
    assert v.found and v.failure is None
    assert v.num_inliers >= 190 and v.num_matches == 500 and v.inlier_ratio == pytest.approx(v.num_inliers / 500)
    assert v.agree[:190].mean() > 0.95 and not v.agree[200:].any()


def test_judge_refuses_a_few_chance_agreements_among_many_matches():
    """12 agreeing matches pass min_inliers 10, but among 10,000 putative matches they are chance (0.12 %)."""
    rng = np.random.default_rng(1)
    t = make_transform(random_rotation(rng), rng.uniform(-1, 1, 3))
    src, ref = _matches(rng, 10000, 12, t)
    v = judge(t, src, ref, 0.36, 0.03, Acceptance(0.05))
    assert not v.found and "min_inlier_ratio" in v.failure and "12 of 10000" in v.failure


def test_judge_refuses_matches_that_agree_on_one_plane_only():
    """Agreement confined to a plane (a mirror image of the scan agrees there) fixes no rigid transform."""
    rng = np.random.default_rng(4)
    src = rng.uniform(-2, 2, (300, 3))
    src[:100, 2] = rng.normal(0, 0.005, 100)  # the first 100 on the plane z = 0
    ref = rng.uniform(-2, 2, (300, 3))
    ref[:100] = src[:100]
    v = judge(np.eye(4), src, ref, 0.4, 0.02, Acceptance(0.05))
    assert not v.found and "one plane" in v.failure and v.spread < 0.01
    ref[100:200] = src[100:200]  # and off the plane too: three dimensions
    assert judge(np.eye(4), src, ref, 0.4, 0.02, Acceptance(0.05)).found


def test_principal_spread():
    rng = np.random.default_rng(5)
    assert principal_spread(rng.normal(size=(2000, 3))) > 0.9
    assert principal_spread(np.c_[rng.normal(size=(500, 2)), np.zeros(500)]) == pytest.approx(0.0, abs=1e-6)
    assert principal_spread(np.zeros((3, 3))) == 0.0


@pytest.mark.parametrize("fitness, count, word", [(0.01, 300, "min_fitness"), (0.5, 8, "min_inliers"),
                                                  (float("nan"), 300, "min_fitness")])
def test_judge_names_the_failed_criterion(fitness, count, word):
    rng = np.random.default_rng(2)
    t = make_transform(random_rotation(rng), rng.uniform(-1, 1, 3))
    src, ref = _matches(rng, 400, count, t)
    v = judge(t, src, ref, fitness, 0.02, Acceptance(0.05))
    assert not v.found and word in v.failure


def test_judge_counts_at_the_protocol_distance_not_a_wider_one():
    """Matches 8 cm off agree at an estimator's 16 cm radius, not at the protocol's 5 cm."""
    rng = np.random.default_rng(3)
    src = rng.uniform(-2, 2, (100, 3))
    off = rng.normal(size=(100, 3))
    ref = src + 0.08 * off / np.linalg.norm(off, axis=1, keepdims=True)
    assert judge(np.eye(4), src, ref, 0.5, 0.05, Acceptance(0.16)).found
    v = judge(np.eye(4), src, ref, 0.5, 0.05, Acceptance(0.05))
    assert not v.found and v.num_inliers == 0


def test_no_hypothesis_and_non_finite_estimates_are_failures():
    src = ref = np.zeros((5, 3))
    none = judge(np.eye(4), src, ref, 1.0, 0.0, Acceptance(0.05), hypothesis=False, no_hypothesis="none")
    assert none.failure == "none"
    bad = np.eye(4)
    bad[0, 3] = np.nan
    assert "not finite" in judge(bad, src, ref, 1.0, 0.0, Acceptance(0.05)).failure


def test_from_eval_takes_the_protocol_distance_and_config_thresholds():
    ev = get_config("cpu_demo").eval
    a = Acceptance.from_eval(ev)
    assert a.distance == ev.ransac_distance and a.min_inliers == ev.min_inliers
    assert a.min_inlier_ratio == ev.min_inlier_ratio and a.min_fitness == ev.min_fitness
    assert a.min_spread == ev.min_spread
    b = Acceptance.from_eval(EvalConfig(), 0.3, min_inliers=None, min_fitness=0.2)
    assert (b.distance, b.min_inliers, b.min_fitness) == (0.3, EvalConfig().min_inliers, 0.2)


def test_evaluation_reports_found_and_wrong_of_found(tmp_path):
    """The evaluation's per-pair rows carry the acceptance test's verdict, and its summary the shares."""
    from gmonet_jax.config import EvalConfig
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.registration import FPFHDescriber, evaluate
    from tests.registration.conftest import make_pair

    pairs = []
    for k in range(2):
        src, ref, t = make_pair(k, n=1500)
        pairs.append(PairSample(src=src, ref=ref, transform=t, meta={"scene": "room", "ref_id": k, "src_id": k + 10,
                                                                      "index": k}))
    report = evaluate(pairs, FPFHDescriber(0.05), EvalConfig(samples=(500,), ransac_iterations=5000),
                      benchmark="synthetic", on_missing_info="rmse", progress=False)
    rows = report.records[(500, 0)]
    assert all(r.fitness == r.fitness and r.agreeing >= 0 for r in rows)  # measured, not left at the defaults
    summary = report.summary(500)
    assert summary["found_rate"] == sum(r.found for r in rows) / 2
    found = [r for r in rows if r.found]
    if found:
        assert summary["false_found_rate"] == sum(not r.success for r in found) / len(found)
    assert "found (%)" in report.table() and "wrong of found (%)" in report.table()


def test_contest_refuses_a_mirror_image_and_an_ambiguous_estimate():
    """Criterion 5. (a) Matches of a mirrored scan: a motion lines up a part of them (here the 60 on a symmetric
    slab), but a mirror-image transform explains all 300 - refused. (b) Two motions far apart, each explaining
    150 matches: whichever is the estimate, the other is a rival as strong - refused as ambiguous. (c) One motion
    explaining 150 and chance among the rest: accepted, with the contest's numbers showing why."""
    from gmonet_jax.registration.acceptance import contest

    rng = np.random.default_rng(7)
    flip = np.diag([-1.0, 1.0, 1.0])
    src = rng.uniform(-2, 2, (400, 3))
    ref = rng.uniform(-2, 2, (400, 3))
    ref[:300] = src[:300] @ flip.T  # a mirrored copy: ref = reflection of src
    src[:60, 0] = rng.normal(0, 0.003, 60)  # 60 of them on the mirror plane x = 0, where the identity agrees too
    ref[:60] = src[:60] @ flip.T
    v = judge(np.eye(4), src, ref, 0.4, 0.02, Acceptance(0.05, min_spread=0.0))
    assert not v.found and "mirror image" in v.failure, v.failure

    t1 = make_transform(random_rotation(rng), rng.uniform(-1, 1, 3))
    t2 = make_transform(random_rotation(rng), rng.uniform(-1, 1, 3))
    src = rng.uniform(-2, 2, (600, 3))
    ref = rng.uniform(-2, 2, (600, 3))
    ref[:150] = apply_transform(src[:150], t1)
    ref[150:300] = apply_transform(src[150:300], t2)
    v = judge(t1, src, ref, 0.4, 0.02, Acceptance(0.05))
    assert not v.found and "ambiguous" in v.failure, v.failure

    ref[150:300] = rng.uniform(-2, 2, (150, 3))
    v = judge(t1, src, ref, 0.4, 0.02, Acceptance(0.05))
    assert v.found, v.failure
    c = contest(src, ref, v.agree, t1, 0.05)
    assert c.mirror < 0.8 * v.num_inliers and c.rival < 0.8 * v.num_inliers
    assert judge(t1, src, ref, 0.4, 0.02, Acceptance(0.05, contest_iterations=0)).found  # contest off
    assert judge(t1, src, ref, 0.4, 0.02, Acceptance(0.05), rivals=(t2,)).found  # a rival nothing agrees with
    # the estimator's own rival (LGR's best far hypothesis) counts where the contest's RANSAC misses it
    ref[150:300] = apply_transform(src[150:300], t2)
    few = Acceptance(0.05, contest_iterations=1)
    assert not judge(t1, src, ref, 0.4, 0.02, few, rivals=(t2,)).found
    assert "ambiguous" in judge(t1, src, ref, 0.4, 0.02, few, rivals=(t2,)).failure
