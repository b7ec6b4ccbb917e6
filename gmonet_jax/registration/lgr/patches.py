"""The "patches" grouping: one group of LGR correspondences per superpoint match, from the two patches.

The superpoints are matched by their features (:func:`coarse_matches`, GeoTransformer's coarse matching); inside
each matched pair of patches the fine features go through entropic OT and the mutual matches are kept
(:func:`patch_correspondences`, GMONet's own fine matching); :func:`lgr.core.lgr` makes one hypothesis per
superpoint match. Needs a network whose superpoint features match (``lgr.consistency`` does without).
``lgr.reference`` shares :func:`coarse_matches` and :class:`PatchCorrespondences`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gmonet_jax.registration.lgr.config import LGRConfig
from gmonet_jax.registration.lgr.core import LGRResult, lgr
from gmonet_jax.solvers.sinkhorn import sinkhorn

__all__ = ["VERIFICATION", "PatchCorrespondences", "coarse_matches", "patch_correspondences", "register_patches"]

#: the heaviest correspondences that score and refine the hypotheses (``lgr.core.lgr``'s ``verification``)
VERIFICATION = 4096


class PatchCorrespondences(NamedTuple):
    """Grouped fine correspondences for :func:`lgr` (G coarse matches x k patch points).

    src, ref: (G, k, 3) corresponding points (src frame, ref frame); weights: (G, k) >= 0 (0 = none);
    ref_nodes, src_nodes: (G,) int32 the coarse matches' superpoints; coarse_scores: (G,) their scores.
    """

    src: jax.Array
    ref: jax.Array
    weights: jax.Array
    ref_nodes: jax.Array
    src_nodes: jax.Array
    coarse_scores: jax.Array


def coarse_matches(ref_feats: jax.Array, src_feats: jax.Array, ref_mask: jax.Array, src_mask: jax.Array,
                   num: int, dual_normalization: bool = True) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The ``num`` best superpoint matches by feature affinity (GeoTransformer's coarse matching):
    S = exp(-|f_i - f_j|^2) over real superpoints, dual-normalised (S / row sum x S / column sum) unless
    ``dual_normalization`` is False.

    (Nr, D), (Ns, D), masks (Nr,), (Ns,) -> (ref index (num,), src index (num,), score (num,)), best first (ties:
    the smaller flat index first); scores of pairs with a padded superpoint are 0."""
    valid = ref_mask[:, None] & src_mask[None, :]
    d2 = jnp.maximum(jnp.sum(jnp.square(ref_feats), 1)[:, None] + jnp.sum(jnp.square(src_feats), 1)[None, :]
                     - 2.0 * ref_feats @ src_feats.T, 0.0)
    score = jnp.where(valid, jnp.exp(-d2), 0.0)
    if dual_normalization:
        score = (score / jnp.maximum(score.sum(1, keepdims=True), 1e-12)
                 * (score / jnp.maximum(score.sum(0, keepdims=True), 1e-12)))
    num = min(num, score.size)
    top, flat = jax.lax.top_k(score.reshape(-1), num)
    return (flat // score.shape[1]).astype(jnp.int32), (flat % score.shape[1]).astype(jnp.int32), top


def _patch_plan(sim: jax.Array, rmask: jax.Array, cmask: jax.Array, temperature: float, iters: int) -> jax.Array:
    """Entropic OT on one patch pair: plan ~ exp(sim / T) with uniform marginals on the real points."""
    p = rmask / jnp.maximum(rmask.sum(), 1.0)
    q = cmask / jnp.maximum(cmask.sum(), 1.0)
    return sinkhorn(-sim / temperature, p.astype(sim.dtype), q.astype(sim.dtype), epsilon=1.0, num_iters=iters).plan


def patch_correspondences(ref_points: jax.Array, ref_feats: jax.Array, ref_overlap: jax.Array,
                          ref_patches: jax.Array, src_points: jax.Array, src_feats: jax.Array,
                          src_overlap: jax.Array, src_patches: jax.Array, ref_nodes: jax.Array,
                          src_nodes: jax.Array, coarse_scores: jax.Array, num_ref: jax.Array, num_src: jax.Array,
                          temperature: float = 0.1, iters: int = 10) -> PatchCorrespondences:
    """Per coarse match, mutual fine matches inside the two patches (GMONet's layout feeding :func:`lgr`).

    Within the patch pair the fine features' inner products go through entropic OT (Sinkhorn, temperature T on
    the cosine similarity, uniform marginals on the patches' real points); each ref patch point is matched to
    the src point its plan row prefers, kept when that choice is mutual (the plan column prefers it back). The
    weight of a match is its plan entry x patch size (1 for a confident one-to-one match) x the two points'
    predicted overlap scores x the coarse score.

    Args: fine points / feats / overlap of each cloud ((Nf, 3), (Nf, Df), (Nf,)), patches (Nc, k) indices into
      the fine level padded with the fine count, the coarse matches (G,), the real fine counts ().
    """
    k = ref_patches.shape[1]

    def one(rn, sn, cs):
        ri, si = ref_patches[rn], src_patches[sn]  # (k,)
        rmask, smask = ri < num_ref, si < num_src
        ri, si = jnp.where(rmask, ri, 0), jnp.where(smask, si, 0)
        sim = ref_feats[ri] @ src_feats[si].T  # (k, k)
        plan = _patch_plan(sim, rmask, smask, temperature, iters)
        col = jnp.argmax(plan, axis=1)  # each ref point's preferred src point
        back = jnp.argmax(plan, axis=0)  # each src point's preferred ref point
        mutual = (back[col] == jnp.arange(k)) & rmask & smask[col]
        w = plan[jnp.arange(k), col] * k * ref_overlap[ri] * src_overlap[si[col]] * cs
        return src_points[si[col]], ref_points[ri], jnp.where(mutual, w, 0.0)

    src, ref, w = jax.vmap(one)(ref_nodes, src_nodes, coarse_scores)
    return PatchCorrespondences(src, ref, w, ref_nodes, src_nodes, coarse_scores)


@jax.jit
def register_patches(outputs, patches: jax.Array, lengths: jax.Array, fine_level: int | jax.Array,
                     config: LGRConfig) -> tuple[LGRResult, PatchCorrespondences]:
    """GMONet's outputs for one pair -> LGR estimate, one group per superpoint match (device only; vmap over
    pairs).

    outputs: ``model.gmonet.Outputs`` of the pair; patches: (2, Nc, k) the batch's superpoint patches; lengths:
    (2, L) the batch's real counts; fine_level: the level of ``outputs.fine_*``; config: its ``num_coarse``,
    ``temperature``, ``sinkhorn_iters``, ``acceptance_radius`` and ``refinements``.
    """
    ref_nodes, src_nodes, scores = coarse_matches(outputs.coarse_feats[0], outputs.coarse_feats[1],
                                                  outputs.coarse_mask[0], outputs.coarse_mask[1], config.num_coarse)
    corr = patch_correspondences(
        outputs.fine_points[0], outputs.fine_feats[0], outputs.fine_overlap[0], patches[0],
        outputs.fine_points[1], outputs.fine_feats[1], outputs.fine_overlap[1], patches[1],
        ref_nodes, src_nodes, scores, lengths[0, fine_level], lengths[1, fine_level], config.temperature,
        config.sinkhorn_iters)
    res = lgr(corr.src, corr.ref, corr.weights, acceptance_radius=config.acceptance_radius,
              num_refinements=config.refinements, verification=VERIFICATION)
    return res, corr
