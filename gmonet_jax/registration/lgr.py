"""Local-to-global registration (LGR) in pure JAX: RANSAC-free, jit-compiled, vmap-able over pairs.

The estimator of GeoTransformer's evaluation, written from its description (Qin et al. 2022, Sec. 3.5): the
correspondences come in groups (one group per coarse superpoint match, its fine correspondences); every group
gives one rigid hypothesis by weighted SVD (Kabsch); each hypothesis is scored by the weighted number of *all*
correspondences it explains within ``acceptance_radius``; the best one is refined by re-weighted SVD on its
inliers for a few steps. Fixed shapes with weights as masks (weight 0 = padding), so a batch of pairs is one
``jax.vmap``.

* :func:`weighted_kabsch` - (R, t) minimising sum_i w_i |R s_i + t - r_i|^2, reflection-safe, degenerate-safe.
* :func:`lgr` - the estimator on grouped correspondences -> :class:`LGRResult`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["LGRResult", "weighted_kabsch", "lgr", "to_transform"]


class LGRResult(NamedTuple):
    """Output of :func:`lgr` for one pair (add a leading B under vmap).

    transform:   (4, 4) float32, maps src -> ref (identity when ``ok`` is False).
    ok:          () bool, a non-degenerate hypothesis explained at least ``min_inliers`` correspondences.
    num_inliers: () int32, correspondences within the acceptance radius under ``transform``.
    inlier_mask: (C,) bool over the flattened correspondences (group-major).
    best_group:  () int32, the group whose hypothesis won.
    """

    transform: jax.Array
    ok: jax.Array
    num_inliers: jax.Array
    inlier_mask: jax.Array
    best_group: jax.Array


def to_transform(rotation: jax.Array, translation: jax.Array) -> jax.Array:
    """(3, 3), (3,) -> (4, 4) homogeneous transform."""
    top = jnp.concatenate([rotation, translation[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], rotation.dtype)], axis=0)


def weighted_kabsch(src: jax.Array, ref: jax.Array, weights: jax.Array, rank_tol: float = 1e-6
                    ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Rigid (R, t) minimising sum_i w_i |R src_i + t - ref_i|^2.

    Args:
      src, ref: (N, 3) corresponding points; weights: (N,) >= 0 (0 = ignore the row).
      rank_tol: the second singular value of the weighted cross-covariance must exceed ``rank_tol`` x the
        first for the rotation to be determined (fails for collinear or coincident points).
    Returns:
      (R (3, 3) with det +1 - a reflection is never returned -, t (3,), ok () bool). ``ok`` is False for fewer
      than 3 positively weighted rows or a rank-deficient (collinear) set; R, t are then still finite (identity
      rotation and the weighted centroid offset, or 0).
    """
    w = jnp.maximum(weights, 0.0)
    total = jnp.sum(w)
    safe = jnp.where(total > 0, total, 1.0)
    cs = jnp.sum(w[:, None] * src, axis=0) / safe
    cr = jnp.sum(w[:, None] * ref, axis=0) / safe
    h = ((src - cs) * w[:, None]).T @ (ref - cr) / safe  # (3, 3) cross-covariance
    u, s, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    d = jnp.where(d == 0, 1.0, d)
    rot = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0], h.dtype).at[2].set(d)) @ u.T
    ok = (jnp.sum(w > 0) >= 3) & (s[1] > rank_tol * jnp.maximum(s[0], 1e-30)) & jnp.all(jnp.isfinite(rot))
    rot = jnp.where(ok, rot, jnp.eye(3, dtype=h.dtype))
    t = cr - rot @ cs
    return rot, jnp.where(jnp.isfinite(t), t, 0.0), ok


@partial(jax.jit, static_argnames=("num_refinements", "min_inliers"))
def lgr(src: jax.Array, ref: jax.Array, weights: jax.Array, acceptance_radius: float = 0.1,
        num_refinements: int = 5, min_inliers: int = 3) -> LGRResult:
    """Local-to-global registration of grouped correspondences.

    Args:
      src, ref: (G, P, 3) correspondences, group g = the fine correspondences of coarse match g (src -> ref).
      weights: (G, P) >= 0 confidence of each correspondence; 0 marks padding (a group with fewer than 3
        positive weights gives no hypothesis).
      acceptance_radius: a correspondence is an inlier of (R, t) when |R s + t - r| < radius (metres).
      num_refinements: re-weighted SVD steps on the best hypothesis' inliers (static).
      min_inliers: fewer inliers than this -> ``ok`` False (static).
    Returns: :class:`LGRResult`.
    """
    g, p = weights.shape
    flat_s, flat_r, flat_w = src.reshape(g * p, 3), ref.reshape(g * p, 3), weights.reshape(g * p)
    valid = flat_w > 0
    r2 = acceptance_radius * acceptance_radius

    def inliers(rot, t):
        res = jnp.sum(jnp.square(flat_s @ rot.T + t - flat_r), axis=-1)
        return valid & (res < r2)

    rots, ts, oks = jax.vmap(weighted_kabsch)(src, ref, weights)  # one hypothesis per group
    scores = jax.vmap(lambda r, t: jnp.sum(jnp.where(inliers(r, t), flat_w, 0.0)))(rots, ts)
    scores = jnp.where(oks, scores, -1.0)
    best = jnp.argmax(scores).astype(jnp.int32)
    rot, t, ok = rots[best], ts[best], oks[best]

    def refine(_, carry):
        rot, t, ok = carry
        mask = inliers(rot, t)
        r_new, t_new, ok_new = weighted_kabsch(flat_s, flat_r, jnp.where(mask, flat_w, 0.0))
        keep = ok_new  # a refinement that degenerates keeps the previous estimate
        return jnp.where(keep, r_new, rot), jnp.where(keep, t_new, t), ok | ok_new

    rot, t, ok = jax.lax.fori_loop(0, num_refinements, refine, (rot, t, ok))
    mask = inliers(rot, t)
    count = jnp.sum(mask).astype(jnp.int32)
    ok = ok & (jnp.max(scores) >= 0) & (count >= min_inliers)
    transform = jnp.where(ok, to_transform(rot, t), jnp.eye(4, dtype=rot.dtype))
    return LGRResult(transform=transform, ok=ok, num_inliers=count, inlier_mask=mask, best_group=best)
