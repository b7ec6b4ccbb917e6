"""Local-to-global registration (LGR) in pure JAX: RANSAC-free, jit-compiled, vmap-able over pairs.

The estimator of GeoTransformer's evaluation, written from its description (Qin et al. 2022, Sec. 3.5): the
correspondences come in groups (how they are grouped is the business of the grouping modules beside this one:
``patches``, ``reference``, ``consistency``); every group gives one rigid hypothesis by weighted SVD (Kabsch);
each hypothesis is scored by the weighted number of *all* correspondences it explains within
``acceptance_radius``; the best one is refined by re-weighted SVD on its inliers for a few steps. Fixed shapes
with weights as masks (weight 0 = padding), so a batch of pairs is one ``jax.vmap``.

* :func:`weighted_kabsch` - (R, t) minimising sum_i w_i |R s_i + t - r_i|^2, reflection-safe, degenerate-safe.
* :func:`lgr` - the estimator on grouped correspondences -> :class:`LGRResult`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["RIVAL_DEGREES", "RIVAL_RADII", "LGRResult", "lgr", "squared_residuals", "to_transform",
           "weighted_kabsch"]


class LGRResult(NamedTuple):
    """Output of :func:`lgr` for one pair (add a leading B under vmap).

    transform:   (4, 4) float32, maps src -> ref (identity when ``ok`` is False).
    ok:          () bool, a non-degenerate hypothesis explained at least ``min_inliers`` correspondences.
    num_inliers: () int32, correspondences within the acceptance radius under ``transform``.
    inlier_mask: (C,) bool over the flattened correspondences (group-major).
    best_group:  () int32, the group whose hypothesis won.
    rival:       (4, 4) the best-scoring hypothesis far from ``transform`` (:data:`RIVAL_DEGREES` /
                 :data:`RIVAL_RADII` at the correspondences' centroid), which the acceptance test weighs against
                 it; the identity when ``rival_ok`` is False (no such hypothesis).
    rival_ok:    () bool.
    """

    transform: jax.Array
    ok: jax.Array
    num_inliers: jax.Array
    inlier_mask: jax.Array
    best_group: jax.Array
    rival: jax.Array
    rival_ok: jax.Array


#: a hypothesis is a rival of the estimate when it turns by more than this many degrees from it, or moves the
#: correspondences' centroid by more than this many acceptance radii (registration.acceptance uses the same)
RIVAL_DEGREES, RIVAL_RADII = 10.0, 3.0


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


def squared_residuals(rot: jax.Array, t: jax.Array, src: jax.Array, ref: jax.Array) -> jax.Array:
    """|R src_i + t - ref_i|^2 of (C, 3) correspondences under (..., 3, 3) rotations and (..., 3) translations ->
    (..., C). Written out per coordinate: a batched (C, 3) x (3, 3) product is a slow call on XLA's CPU backend,
    these nine multiply-adds fuse into one pass."""
    total = 0.0
    for i in range(3):
        e = (rot[..., i, 0, None] * src[:, 0] + rot[..., i, 1, None] * src[:, 1] + rot[..., i, 2, None] * src[:, 2]
             + t[..., i, None] - ref[:, i])
        total = total + e * e
    return total


@partial(jax.jit, static_argnames=("num_refinements", "min_inliers", "score", "verification"))
def lgr(src: jax.Array, ref: jax.Array, weights: jax.Array, acceptance_radius: float = 0.1,
        num_refinements: int = 5, min_inliers: int = 3, score: str = "count",
        verification: int | None = None, corr: tuple[jax.Array, jax.Array, jax.Array] | None = None
        ) -> LGRResult:
    """Local-to-global registration of grouped correspondences.

    Args:
      src, ref: (G, P, 3) correspondences, group g = the fine correspondences of coarse match g (src -> ref).
      weights: (G, P) >= 0 confidence of each correspondence; 0 marks padding (a group with fewer than 3
        positive weights gives no hypothesis).
      acceptance_radius: a correspondence is an inlier of (R, t) when |R s + t - r| < radius (metres).
      num_refinements: re-weighted SVD steps on the best hypothesis' inliers (static).
      min_inliers: fewer inliers than this -> ``ok`` False (static).
      score: a hypothesis' score, "count" (its inliers, the reference's) or "weight" (their summed weights).
      verification: score and refine on the ``verification`` correspondences of largest weight only (static;
        None: all G x P). Hypotheses x correspondences is the cost that grows fastest.
      corr: (src (C, 3), ref (C, 3), weights (C,)) the correspondences that score and refine the hypotheses,
        when they are not the groups' own (groups that overlap, e.g. ``lgr.consistency``).
    Returns: :class:`LGRResult` (``inlier_mask`` over the verification set, or over ``corr``, when given).
    """
    if score not in ("count", "weight"):
        raise ValueError(f"score must be 'count' or 'weight', got {score!r}")
    g, p = weights.shape
    if corr is None:
        flat_s, flat_r, flat_w = src.reshape(g * p, 3), ref.reshape(g * p, 3), weights.reshape(g * p)
    else:
        flat_s, flat_r, flat_w = corr
    if verification is not None and verification < flat_w.shape[0]:
        flat_w, keep = jax.lax.top_k(flat_w, verification)
        flat_s, flat_r = flat_s[keep], flat_r[keep]
    valid = flat_w > 0
    r2 = acceptance_radius * acceptance_radius

    def inliers(rot, t):
        return valid & (squared_residuals(rot, t, flat_s, flat_r) < r2)

    rots, ts, oks = jax.vmap(weighted_kabsch)(src, ref, weights)  # one hypothesis per group
    credit = flat_w if score == "weight" else jnp.ones_like(flat_w)
    scores = jnp.sum(jnp.where(inliers(rots, ts), credit, 0.0), axis=-1)  # (G,) all hypotheses in one pass
    scores = jnp.where(oks, scores, -1.0)
    best = jnp.argmax(scores).astype(jnp.int32)
    rot, t, ok = rots[best], ts[best], oks[best]

    # Re-weighted SVD on the inliers, at most num_refinements steps. A step whose inlier set equals the previous
    # one reached a fixed point (the same weights give the same fit, so every later step would repeat it): the
    # loop stops there, with the result of running all the steps.
    def refine(carry):
        i, rot, t, ok, mask, _ = carry
        r_new, t_new, ok_new = weighted_kabsch(flat_s, flat_r, jnp.where(mask, flat_w, 0.0))
        # a refinement that degenerates keeps the previous estimate
        rot, t = jnp.where(ok_new, r_new, rot), jnp.where(ok_new, t_new, t)
        new_mask = inliers(rot, t)
        return i + 1, rot, t, ok | ok_new, new_mask, jnp.any(new_mask != mask)

    def more(carry):
        return (carry[0] < num_refinements) & carry[5]

    _, rot, t, ok, mask, _ = jax.lax.while_loop(more, refine, (0, rot, t, ok, inliers(rot, t), True))
    count = jnp.sum(mask).astype(jnp.int32)
    ok = ok & (jnp.max(scores) >= 0) & (count >= min_inliers)
    transform = jnp.where(ok, to_transform(rot, t), jnp.eye(4, dtype=rot.dtype))

    # the best hypothesis far from the estimate: the estimate's rival in the acceptance test
    centre = jnp.sum(jnp.where(valid[:, None], flat_s, 0.0), 0) / jnp.maximum(jnp.sum(valid), 1)
    cos = (jnp.einsum("gij,ij->g", rots, rot) - 1.0) / 2.0  # trace(R_g R^T) = sum(R_g * R)
    moved = jnp.linalg.norm(jnp.einsum("gij,j->gi", rots, centre) + ts - (rot @ centre + t), axis=-1)
    far = (cos < jnp.cos(jnp.deg2rad(RIVAL_DEGREES))) | (moved > RIVAL_RADII * acceptance_radius)
    rival_scores = jnp.where(far & oks, scores, -1.0)
    r = jnp.argmax(rival_scores)
    rival_ok = ok & (rival_scores[r] > 0)
    rival = jnp.where(rival_ok, to_transform(rots[r], ts[r]), jnp.eye(4, dtype=rot.dtype))
    return LGRResult(transform=transform, ok=ok, num_inliers=count, inlier_mask=mask, best_group=best,
                     rival=rival, rival_ok=rival_ok)
