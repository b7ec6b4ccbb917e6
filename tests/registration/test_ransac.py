"""The Open3D bridge on synthetic pairs with known transforms; seeding; bad input."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.geometry import relative_rotation_error, relative_translation_error
from gmonet_jax.registration.ransac import (
    RansacSettings,
    alignment_fitness,
    ransac_correspondences,
    ransac_features,
    refine_icp,
)

FAST = RansacSettings(iterations=2000)


def corrupted_correspondences(n, outlier_fraction, rng):
    corr = np.stack([np.arange(n), np.arange(n)], 1)
    bad = rng.choice(n, int(outlier_fraction * n), replace=False)
    corr[bad, 1] = rng.integers(0, n, len(bad))
    return corr


def test_recovers_transform_with_outliers(pair):
    src, ref, t = pair
    corr = corrupted_correspondences(len(src), 0.7, np.random.default_rng(0))
    res = ransac_correspondences(src, ref, corr, FAST, seed=0)
    assert relative_rotation_error(res.transform[:3, :3], t[:3, :3]) < 1.0
    assert relative_translation_error(res.transform[:3, 3], t[:3, 3]) < 0.02
    assert res.num_correspondences == len(corr)
    assert 0.25 * len(corr) < res.num_inliers <= len(corr)
    assert res.fitness > 0.9  # every src point lands on ref


def test_seeded_runs_repeat(pair):
    src, ref, _ = pair
    corr = corrupted_correspondences(len(src), 0.9, np.random.default_rng(1))
    settings = RansacSettings(iterations=200, confidence=1.0)
    a = ransac_correspondences(src, ref, corr, settings, seed=3).transform
    b = ransac_correspondences(src, ref, corr, settings, seed=3).transform
    np.testing.assert_array_equal(a, b)


def test_feature_matching_variant_and_icp(pair):
    src, ref, t = pair
    # descriptors: the point's position in the ref frame plus noise - distinctive, like a perfect network
    rng = np.random.default_rng(2)
    ref_f = ref + rng.normal(0, 0.005, ref.shape)
    src_f = (src @ t[:3, :3].T + t[:3, 3]) + rng.normal(0, 0.005, src.shape)
    res = ransac_features(src, ref, src_f, ref_f, FAST, mutual=True, seed=0)
    assert relative_rotation_error(res.transform[:3, :3], t[:3, :3]) < 1.0
    perturbed = res.transform.copy()
    perturbed[:3, 3] += [0.02, -0.01, 0.01]
    refined = refine_icp(src, ref, perturbed, distance=0.05)
    assert relative_translation_error(refined[:3, 3], t[:3, 3]) < 0.005
    fit, rmse = alignment_fitness(src, ref, refined, 0.05)
    assert fit > 0.99 and rmse < 0.005


def test_kitti_settings():
    s = RansacSettings.kitti()
    assert (s.distance, s.ransac_n, s.iterations, s.confidence) == (0.3, 4, 50000, 0.999)
    from gmonet_jax.config import get_config

    k = RansacSettings.from_eval(get_config("kitti").eval)
    assert (k.distance, k.ransac_n) == (0.3, 4)


def test_bad_input(pair):
    src, ref, _ = pair
    corr = np.stack([np.arange(10), np.arange(10)], 1)
    with pytest.raises(ValueError, match="only 2 correspondences survive"):
        ransac_correspondences(src, ref, corr[:2], FAST)
    with pytest.raises(ValueError, match="only 0 correspondences"):
        ransac_correspondences(src, ref, np.zeros((0, 2), int), FAST)
    with pytest.raises(ValueError, match="src points: 2 points, RANSAC needs at least ransac_n = 3"):
        ransac_correspondences(src[:2], ref, corr[:2], FAST)
    bad = src.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="src points: 1 points have NaN"):
        ransac_correspondences(bad, ref, corr, FAST)
    with pytest.raises(ValueError, match="out of range"):
        ransac_correspondences(src, ref, corr + len(ref), FAST)
    with pytest.raises(ValueError, match="features contain NaN"):
        ransac_features(src, ref, np.full((len(src), 4), np.nan), np.zeros((len(ref), 4)), FAST)


def test_no_hypothesis_is_flagged(pair):
    src, ref, _ = pair
    rng = np.random.default_rng(0)
    corr = np.stack([np.arange(len(src)), rng.permutation(len(ref))[: len(src)]], 1)  # pure outliers
    res = ransac_correspondences(src, ref, corr, RansacSettings(iterations=300, ransac_n=4), seed=0)
    assert not res.found and np.array_equal(res.transform, np.eye(4))
    good = np.stack([np.arange(len(src)), np.arange(len(src))], 1)
    assert ransac_correspondences(src, ref, good, RansacSettings(iterations=300), seed=0).found
