"""Training augmentation, deterministic from (seed, epoch, index), with the GT transform kept consistent.

Follows the reference recipe (reference-notes sec. 1): a full-range random rotation (Euler zyx, each angle
U[0, 2 pi)) applied to one of the two clouds chosen at random, then (KITTI) a common scale U[a, b] and an
independent shift U[-s, s]^3 per cloud, then uniform noise (U - 0.5) * noise per coordinate. After the rigid /
similarity part, ``ref_aug == T_aug src_aug`` holds exactly for points related by the original ``T``.
"""

from __future__ import annotations

import numpy as np

from gmonet_jax.config import DataConfig
from gmonet_jax.data.batch import PairSample
from gmonet_jax.geometry import apply_transform, make_transform, random_rotation


def sample_rng(seed: int, epoch: int, index: int, stream: int = 0) -> np.random.Generator:
    """A generator determined by (seed, epoch, index, stream) only (independent of worker and order)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), int(index), int(stream)]))


def axis_angle_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle U[0, ``max_angle``] (radians), Rodrigues' formula."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, max_angle)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rotation_limit(cfg: DataConfig, position: int | None) -> float:
    """The largest augmentation angle (degrees) for the training pair at ``position`` (its place in the run:
    epoch x pairs + position in the epoch): ``augment_rotation_deg``, reached linearly from 0 over the first
    ``augment_rotation_ramp`` pairs (None: no curriculum, the full angle)."""
    if cfg.augment_rotation_ramp <= 0 or position is None:
        return float(cfg.augment_rotation_deg)
    return float(cfg.augment_rotation_deg) * min(1.0, (int(position) + 1) / cfg.augment_rotation_ramp)


def augment_pair(sample: PairSample, cfg: DataConfig, rng: np.random.Generator,
                 position: int | None = None) -> PairSample:
    """Augmented copy of ``sample``; ``transform`` is updated so it still maps src onto ref. ``position``: the
    pair's place in the run, for the rotation curriculum (:func:`rotation_limit`).

    Rotation R on ref:  ref' = R ref,            T' = [R] T.
    Rotation R on src:  src' = R src,            T' = T [R]^-1.
    Scale s on both:    x' = s x,                t' = s t.
    Shifts a (ref), b (src): ref' = ref + a, src' = src + b, t' = t + a - R_T b.
    """
    src = np.asarray(sample.src, np.float64)
    ref = np.asarray(sample.ref, np.float64)
    t = np.asarray(sample.transform, np.float64).copy()
    if cfg.augment_rotation:
        limit = rotation_limit(cfg, position)
        rot = random_rotation(rng) if limit >= 180 else axis_angle_rotation(rng, np.radians(limit))
        aug = make_transform(rot, np.zeros(3))
        if rng.random() > 0.5:
            ref = apply_transform(ref, aug)
            t = aug @ t
        else:
            src = apply_transform(src, aug)
            t = t @ aug.T  # aug is a pure rotation: inverse = transpose
    if cfg.augment_scale is not None:
        lo, hi = cfg.augment_scale
        s = rng.uniform(lo, hi)
        src, ref = src * s, ref * s
        t[:3, 3] *= s
    if cfg.augment_shift is not None:
        a = rng.uniform(-cfg.augment_shift, cfg.augment_shift, 3)
        b = rng.uniform(-cfg.augment_shift, cfg.augment_shift, 3)
        ref, src = ref + a, src + b
        t[:3, 3] = t[:3, 3] + a - t[:3, :3] @ b
    if cfg.augment_noise:
        ref = ref + (rng.random(ref.shape) - 0.5) * cfg.augment_noise
        src = src + (rng.random(src.shape) - 0.5) * cfg.augment_noise
    meta = dict(sample.meta, augmented=True)
    return PairSample(src=src.astype(np.float32), ref=ref.astype(np.float32), transform=t, meta=meta)
