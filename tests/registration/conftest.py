"""Small synthetic scenes for registration tests (a few hundred points, known transforms), perfect network outputs
of one (:func:`perfect_outputs`) and LGR settings (:func:`lgr_config`)."""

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


def perfect_outputs(seed=0):
    """A real pyramid (test preset) of a room pair, with 'perfect' network outputs: each point's feature is the
    code of its GT partner (the nearest ref point under the GT transform), so every feature match is right."""
    import jax.numpy as jnp
    from scipy.spatial import cKDTree

    from gmonet_jax.config import get_config
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.data.loader import make_batch
    from gmonet_jax.model.gmonet import Outputs

    src, ref, t = make_pair(seed, n=3000)
    cfg = get_config("test")
    batch = make_batch(PairSample(src, ref, t, {"index": 0}), cfg.data, training=False)
    rng = np.random.default_rng(seed)

    def codes(level, dim):
        n_ref, n_src = batch.lengths[0, level], batch.lengths[1, level]
        pr, ps = batch.points[level][0], batch.points[level][1]
        code = rng.normal(size=(pr.shape[0], dim))
        code /= np.linalg.norm(code, axis=1, keepdims=True)
        moved = apply_transform(ps[:n_src].astype(np.float64), t)
        nearest = cKDTree(pr[:n_ref]).query(moved)[1]
        feats = np.zeros((2,) + code.shape)
        feats[0, :n_ref], feats[1, :n_src] = code[:n_ref], code[nearest]
        mask = np.arange(pr.shape[0])[None] < batch.lengths[:, level][:, None]
        return jnp.asarray(feats, jnp.float32), jnp.asarray(mask)

    fl, cl = cfg.data.fine_level, cfg.data.num_stages - 1
    ff, fm = codes(fl, 16)
    cf, cm = codes(cl, 16)
    out = Outputs(fine_points=jnp.asarray(batch.points[fl]), fine_feats=ff, fine_overlap_logits=jnp.zeros(fm.shape),
                  fine_overlap=fm.astype(jnp.float32), fine_mask=fm, fine_norms=fm.astype(jnp.float32),
                  coarse_points=jnp.asarray(batch.points[cl]),
                  coarse_feats=cf, coarse_overlap_logits=jnp.zeros(cm.shape), coarse_overlap=cm.astype(jnp.float32),
                  coarse_mask=cm)
    return out, batch, t, cfg


def lgr_config(**changes):
    """``LGRConfig`` of the default ``EvalConfig`` with ``changes``."""
    from gmonet_jax.config import EvalConfig
    from gmonet_jax.registration.lgr.config import LGRConfig

    return LGRConfig.from_eval(EvalConfig()).replace(**changes)
