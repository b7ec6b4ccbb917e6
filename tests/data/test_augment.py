"""Augmentation keeps ref ~ T src exactly, stays within its angle and is deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.config import get_config
from gmonet_jax.data.augment import augment_pair, sample_rng
from gmonet_jax.data.batch import PairSample
from gmonet_jax.geometry import apply_transform, check_rigid, inverse_transform, make_transform, random_rotation


def _exact_pair(rng, n=500):
    """ref = T src exactly (same points, src expressed in its own frame)."""
    ref = (rng.random((n, 3)) * [1.0, 0.8, 0.3]).astype(np.float64)
    t = make_transform(random_rotation(rng), rng.normal(size=3))
    src = apply_transform(ref, inverse_transform(t))
    return PairSample(src=src.astype(np.float32), ref=ref.astype(np.float32), transform=t,
                      meta={"scene": "synthetic", "index": 0, "src_id": 1, "ref_id": 0})


@pytest.mark.parametrize("preset", ["3dmatch", "kitti"])
def test_augmentation_keeps_ref_equal_T_src(preset):
    rng = np.random.default_rng(0)
    s = _exact_pair(rng)
    cfg = get_config(preset).data.replace(augment_noise=0.0)
    for k in range(8):  # both branches (rotate ref / rotate src), scale and shift for KITTI
        a = augment_pair(s, cfg, sample_rng(1, 2, k))
        check_rigid(a.transform)
        np.testing.assert_allclose(apply_transform(a.src.astype(np.float64), a.transform), a.ref, atol=2e-5)
        assert not np.allclose(a.ref, s.ref, atol=1e-3) or not np.allclose(a.src, s.src, atol=1e-3)
    if preset == "kitti":  # scaled: pairwise distances change by a common factor
        a = augment_pair(s, cfg, sample_rng(0, 0, 0))
        f = np.linalg.norm(a.ref[1] - a.ref[0]) / np.linalg.norm(s.ref[1] - s.ref[0])
        assert 0.8 <= f <= 1.2 and abs(f - 1) > 1e-4
    # with noise the residual is bounded by the noise amplitude
    cfg = get_config(preset).data
    a = augment_pair(s, cfg, sample_rng(0, 0, 3))
    res = np.linalg.norm(apply_transform(a.src.astype(np.float64), a.transform) - a.ref, axis=1).max()
    assert 0 < res <= np.sqrt(3) * cfg.augment_noise + 1e-5  # two noise vectors, each |n| <= sqrt(3)/2 noise


def test_bounded_rotation_augmentation_stays_within_its_angle():
    """``augment_rotation_deg`` < 180: the augmentation rotates by at most that angle, keeps ref = T src, and
    reaches near the bound; 180 keeps the reference's full-range draw (the same numbers as before)."""
    from gmonet_jax.data.augment import axis_angle_rotation
    from gmonet_jax.geometry import relative_rotation_error

    rng = np.random.default_rng(0)
    s = _exact_pair(rng)
    cfg = get_config("3dmatch").data.replace(augment_noise=0.0, augment_rotation_deg=30.0)
    angles = []
    for k in range(40):
        a = augment_pair(s, cfg, sample_rng(1, 2, k))
        np.testing.assert_allclose(apply_transform(a.src.astype(np.float64), a.transform), a.ref, atol=2e-5)
        angles.append(relative_rotation_error(a.transform[:3, :3], s.transform[:3, :3]))
    assert max(angles) <= 30.0 + 1e-6 and max(angles) > 20.0
    r = axis_angle_rotation(np.random.default_rng(3), np.radians(10))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    full = get_config("3dmatch").data.replace(augment_noise=0.0)
    rng_a, rng_b = sample_rng(0, 0, 5), sample_rng(0, 0, 5)
    a = augment_pair(s, full, rng_a)
    aug = make_transform(random_rotation(rng_b), np.zeros(3))
    expected = aug @ s.transform if rng_b.random() > 0.5 else s.transform @ aug.T
    np.testing.assert_allclose(a.transform, expected, atol=1e-12)


def test_augmentation_deterministic():
    s = _exact_pair(np.random.default_rng(1))
    cfg = get_config("3dmatch").data
    a1, a2 = augment_pair(s, cfg, sample_rng(3, 1, 5)), augment_pair(s, cfg, sample_rng(3, 1, 5))
    np.testing.assert_array_equal(a1.src, a2.src)
    np.testing.assert_array_equal(a1.transform, a2.transform)
    b = augment_pair(s, cfg, sample_rng(3, 2, 5))
    assert not np.allclose(a1.transform, b.transform)


def test_rotation_curriculum_rises_with_the_pairs_position():
    """``augment_rotation_ramp``: the largest angle grows linearly with the pair's place in the run up to
    ``augment_rotation_deg``; pairs early in the ramp turn by little, after it by up to the full range; the
    loader hands every pair its global position (the same after a resume)."""
    from gmonet_jax.data.augment import rotation_limit
    from gmonet_jax.data.loader import make_batch
    from gmonet_jax.geometry import relative_rotation_error

    cfg = get_config("3dmatch").data.replace(augment_noise=0.0, augment_rotation_ramp=100)
    assert [rotation_limit(cfg, k) for k in (0, 49, 99, 500)] == pytest.approx([1.8, 90.0, 180.0, 180.0])
    assert rotation_limit(cfg, None) == 180.0 and rotation_limit(cfg.replace(augment_rotation_ramp=0), 3) == 180.0
    s = _exact_pair(np.random.default_rng(0))
    early = [relative_rotation_error(augment_pair(s, cfg, sample_rng(0, 0, k), 9).transform[:3, :3],
                                     s.transform[:3, :3]) for k in range(30)]
    assert max(early) <= 18.0 + 1e-6
    batch = make_batch(s._replace(meta={"index": 0}), cfg, training=True, position=9)
    plain = make_batch(s._replace(meta={"index": 0}), cfg, training=True)
    assert not np.allclose(batch.transform, plain.transform)  # the position reaches the augmentation


def test_the_loader_gives_each_pair_its_position_in_the_run():
    """With a ramp far longer than the run, the loader's training pairs are barely turned; without one, fully
    (four copies of one pair, so the order of the epoch does not matter)."""
    from gmonet_jax.data.loader import PairLoader
    from gmonet_jax.data.sources import ListSource
    from gmonet_jax.geometry import relative_rotation_error

    cfg = get_config("test").data.replace(augment_noise=0.0)
    pair = _exact_pair(np.random.default_rng(0))
    samples = [pair._replace(meta={"index": k}) for k in range(4)]
    turned = {}
    for ramp in (0, 10**9):
        loader = PairLoader(ListSource(samples), cfg.replace(augment_rotation_ramp=ramp), training=True, seed=0,
                            num_workers=0)
        with loader:
            turned[ramp] = max(relative_rotation_error(np.asarray(b.transform)[:3, :3], pair.transform[:3, :3])
                               for _, b in loader.epoch_iter())
    assert turned[10**9] < 1e-3 and turned[0] > 5.0, turned
