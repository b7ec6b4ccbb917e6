"""Small synthetic scenes for registration tests (a few hundred points, known transforms)."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.geometry import apply_transform, make_transform, random_rotation


def room_points(rng: np.random.Generator, n: int = 1500) -> np.ndarray:
    """Points on an irregular 'room corner': floor, two walls and three boxes (non-symmetric, 3-D structure)."""
    parts = []
    k = n // 6
    parts.append(np.c_[rng.uniform(0, 2.0, k), rng.uniform(0, 1.5, k), np.zeros(k)])  # floor
    parts.append(np.c_[np.zeros(k), rng.uniform(0, 1.5, k), rng.uniform(0, 1.2, k)])  # wall x = 0
    parts.append(np.c_[rng.uniform(0, 2.0, k), np.zeros(k), rng.uniform(0, 1.2, k)])  # wall y = 0
    boxes = (((0.3, 0.4, 0), (0.8, 0.7, 0.5)), ((1.2, 0.2, 0), (1.5, 0.9, 0.9)), ((0.5, 1.0, 0), (0.7, 1.3, 0.2)))
    for lo, hi in boxes:
        lo, hi = np.array(lo), np.array(hi)
        pts = rng.uniform(lo, hi, (k, 3))
        axis = rng.integers(0, 3, k)
        side = rng.integers(0, 2, k)
        pts[np.arange(k), axis] = np.where(side == 1, hi[axis], lo[axis])  # on the box faces
        parts.append(pts)
    return np.concatenate(parts).astype(np.float32)


def make_pair(seed: int = 0, n: int = 1500, noise: float = 0.0):
    """(src, ref, transform src->ref): ref is the room, src the same points moved by the inverse transform."""
    rng = np.random.default_rng(seed)
    ref = room_points(rng, n)
    t = make_transform(random_rotation(rng, max_angle=np.pi / 3), rng.uniform(-0.5, 0.5, 3))
    src = apply_transform(ref.astype(np.float64), np.linalg.inv(t)).astype(np.float32)
    src = src + rng.normal(0, noise, src.shape).astype(np.float32) if noise else src
    return src, ref, t


@pytest.fixture
def pair():
    return make_pair(0)
