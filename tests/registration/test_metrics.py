"""Metrics against hand-computed cases; the gt.info criterion against an explicit quaternion computation."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.geometry import make_transform, random_rotation
from gmonet_jax.registration.metrics import (
    GtInfoLookup,
    GtInfoMissingError,
    PairResult,
    correspondence_rmse,
    gt_info_error,
    inlier_ratio,
    is_consecutive,
    kitti_success,
    summarize,
)


def axis_angle(axis, angle):
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k  # Rodrigues


def test_gt_info_error_matches_explicit_quaternion():
    rng = np.random.default_rng(3)
    gt = make_transform(random_rotation(rng), rng.normal(size=3))
    axis, angle, d = np.array([1.0, -2.0, 0.5]), 0.3, np.array([0.02, -0.05, 0.01])
    delta = make_transform(axis_angle(axis, angle), d)  # the residual T_gt^-1 T_est
    est = gt @ delta
    a = rng.normal(size=(6, 6))
    info = a @ a.T + 6 * np.eye(6)
    # unit quaternion of a rotation by `angle` about unit axis u: (cos(angle/2), sin(angle/2) u)
    q_xyz = np.sin(angle / 2) * axis / np.linalg.norm(axis)
    e = np.concatenate([d, q_xyz])
    expected = float(e @ info @ e) / info[0, 0]
    assert gt_info_error(est, gt, info) == pytest.approx(expected, rel=1e-9)


def test_gt_info_error_sign_of_quaternion_is_w_positive():
    # a rotation by 350 deg about z is -10 deg: q = (cos 175, 0, 0, sin 175) ~ -(cos 5, 0, 0, -sin 5)
    gt = np.eye(4)
    est = make_transform(axis_angle([0, 0, 1], np.radians(350)), np.zeros(3))
    info = np.eye(6)
    info[2, 5] = info[5, 2] = 0.5  # couple t_z and q_z so the sign matters
    est[2, 3] = 0.1
    qz = -np.sin(np.radians(5))  # w >= 0 convention
    e = np.array([0, 0, 0.1, 0, 0, qz])
    assert gt_info_error(est, gt, info) == pytest.approx(e @ info @ e)


def test_gt_info_threshold_pure_translation():
    info = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    est = make_transform(np.eye(3), [0.19, 0.0, 0.0])
    assert gt_info_error(est, np.eye(4), info) == pytest.approx(0.19**2)
    assert gt_info_error(est, np.eye(4), info) < 0.2**2
    est[0, 3] = 0.21
    assert gt_info_error(est, np.eye(4), info) > 0.2**2


def test_gt_info_real_file_identity_is_zero(shared_data):
    root = shared_data / "3dmatch" / "metadata" / "benchmarks"
    if not root.is_dir():
        pytest.skip("benchmarks metadata absent")
    info = GtInfoLookup(root).lookup("3DMatch", "7-scenes-redkitchen", 0, 4)
    assert info.shape == (6, 6) and np.allclose(info, info.T)
    t = make_transform(random_rotation(np.random.default_rng(0)), [1.0, 2.0, 3.0])
    assert gt_info_error(t, t, info) == pytest.approx(0.0, abs=1e-18)


def test_gt_info_lookup_errors(tmp_path):
    scene = tmp_path / "3DMatch" / "scene_a"
    scene.mkdir(parents=True)
    block = "0\t2\t5\n" + "\n".join(" ".join("1" if r == c else "0" for c in range(6)) for r in range(6)) + "\n"
    (scene / "gt.info").write_text(block)
    lookup = GtInfoLookup(tmp_path)
    assert np.allclose(lookup.lookup("3DMatch", "scene_a", 0, 2), np.eye(6))
    with pytest.raises(GtInfoMissingError, match=r"gt.info: no entry for pair \(0, 3\)"):
        lookup.lookup("3DMatch", "scene_a", 0, 3)
    with pytest.raises(GtInfoMissingError, match="scene_b/gt.info does not exist"):
        lookup.lookup("3DMatch", "scene_b", 0, 2)
    with pytest.raises(GtInfoMissingError, match="no gt.info root"):
        GtInfoLookup(None).lookup("3DMatch", "scene_a", 0, 2)
    (scene / "gt.info").write_text("0 2 5\n1 2 3\n")
    with pytest.raises(ValueError, match="gt.info"):
        GtInfoLookup(tmp_path).lookup("3DMatch", "scene_a", 0, 2)


def test_rmse_inlier_ratio_hand_cases():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    est = make_transform(np.eye(3), [0.3, 0.4, 0.0])
    assert correspondence_rmse(est, np.eye(4), pts) == pytest.approx(0.5)
    # ref = src shifted by +1 in x; GT says the same; two of four correspondences are wrong by 0.05 and 0.2
    src = np.array([[0.0, 0, 0], [1, 1, 1], [2, 0, 0], [0, 3, 0]])
    gt = make_transform(np.eye(3), [1.0, 0, 0])
    ref = src + [1.0, 0, 0]
    ref[2] += [0.05, 0, 0]
    ref[3] += [0, 0.2, 0]
    assert inlier_ratio(src, ref, gt, threshold=0.1) == pytest.approx(0.75)
    assert inlier_ratio(src, ref, gt, threshold=0.01) == pytest.approx(0.5)
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), gt) == 0.0


def test_consecutive_and_kitti():
    assert is_consecutive(4, 5) and is_consecutive(4, 4) and not is_consecutive(4, 6)
    gt = np.eye(4)
    ok = make_transform(axis_angle([0, 0, 1], np.radians(4.9)), [1.9, 0, 0])
    bad_r = make_transform(axis_angle([0, 0, 1], np.radians(5.1)), [0, 0, 0])
    bad_t = make_transform(np.eye(3), [0, 2.1, 0])
    assert kitti_success(ok, gt) and not kitti_success(bad_r, gt) and not kitti_success(bad_t, gt)


def _r(scene, ok, counted=True, rre=1.0, rte=0.1, ir=0.1):
    return PairResult(scene, 0, 2, ok, counted, rre, rte, ir, "gt.info", 0.0)


def test_summarize_per_scene_and_pair_weighted():
    results = [
        _r("a", True, rre=2.0, rte=0.2, ir=0.5), _r("a", False, rre=50.0, rte=3.0, ir=0.01),
        _r("a", False, counted=False, ir=0.2),  # consecutive: not in RR, RRE, RTE; in IR / FMR
        _r("b", True, rre=4.0, rte=0.4, ir=0.04), _r("b", True, rre=6.0, rte=0.6, ir=0.06),
        _r("b", True, rre=8.0, rte=0.8, ir=0.08),
    ]
    s = summarize(results, fmr_threshold=0.05)
    assert s["RR"] == pytest.approx((0.5 + 1.0) / 2)  # per scene, then averaged
    assert s["RR_pairs"] == pytest.approx(4 / 5)
    assert s["RRE"] == pytest.approx((2 + 4 + 6 + 8) / 4)
    assert s["RTE"] == pytest.approx((0.2 + 0.4 + 0.6 + 0.8) / 4)
    assert s["IR"] == pytest.approx(((0.5 + 0.01 + 0.2) / 3 + (0.04 + 0.06 + 0.08) / 3) / 2)
    assert s["FMR"] == pytest.approx((2 / 3 + 2 / 3) / 2)
    assert s["counted_pairs"] == 5 and s["successes"] == 4 and s["scenes"] == 2


def test_summarize_no_success_gives_nan_errors():
    s = summarize([_r("a", False)])
    assert s["RR"] == 0.0 and np.isnan(s["RRE"]) and np.isnan(s["RTE"])
