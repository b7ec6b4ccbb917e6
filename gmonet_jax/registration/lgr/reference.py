"""The "reference" grouping: the reference layout's (GeoTransformer's) own test-time fine matching feeding LGR.

One group per superpoint match (:func:`lgr.patches.coarse_matches`, over superpoints with a non-empty patch);
inside each matched pair of patches, learnable log-domain OT with a dustbin on the raw fine features
(:func:`log_optimal_transport`), top-k selection with a confidence threshold (:func:`topk_correspondences`),
then :func:`lgr.core.lgr` scored by inlier counts. The grouping of imported GeoTransformer weights
(``eval.lgr_ot_alpha`` is their learned dustbin score); ``gmonet_jax.reference`` checks it against the fixtures.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gmonet_jax.registration.lgr.config import LGRConfig
from gmonet_jax.registration.lgr.core import LGRResult, lgr
from gmonet_jax.registration.lgr.patches import PatchCorrespondences, coarse_matches
from gmonet_jax.solvers.core import log_scaling

__all__ = ["PatchMatching", "log_optimal_transport", "reference_patch_matching", "register_reference",
           "topk_correspondences"]

_MASKED = -1e12  # the reference's fill for masked score entries (finite: -inf would give inf - inf = NaN)


def log_optimal_transport(scores: jax.Array, row_masks: jax.Array, col_masks: jax.Array, alpha: jax.Array,
                          num_iters: int = 100) -> jax.Array:
    """Log-domain optimal transport with a dustbin row and column (SuperGlue / GeoTransformer), per patch pair.

    scores (B, N, M) similarities, masks (B, N), (B, M) real points, alpha () the learnable dustbin score ->
    (B, N + 1, M + 1) log assignment: marginals 1 on each real point, M_valid (N_valid) on the dustbin row
    (column), normalised by N_valid + M_valid and the normaliser added back; masked entries are -1e12."""
    b, n, m = scores.shape
    row_pad = jnp.concatenate([~row_masks, jnp.zeros((b, 1), bool)], axis=1)  # True = masked
    col_pad = jnp.concatenate([~col_masks, jnp.zeros((b, 1), bool)], axis=1)
    full = jnp.concatenate([jnp.concatenate([scores, jnp.broadcast_to(alpha, (b, n, 1))], axis=2),
                            jnp.broadcast_to(alpha, (b, 1, m + 1))], axis=1).astype(scores.dtype)
    full = jnp.where(row_pad[:, :, None] | col_pad[:, None, :], _MASKED, full)
    nr = jnp.sum(row_masks, axis=1).astype(scores.dtype)
    nc = jnp.sum(col_masks, axis=1).astype(scores.dtype)
    norm = -jnp.log(nr + nc)  # (B,)
    log_mu = jnp.concatenate([jnp.broadcast_to(norm[:, None], (b, n)), (jnp.log(nc) + norm)[:, None]], axis=1)
    log_nu = jnp.concatenate([jnp.broadcast_to(norm[:, None], (b, m)), (jnp.log(nr) + norm)[:, None]], axis=1)
    log_mu = jnp.where(row_pad, _MASKED, log_mu)
    log_nu = jnp.where(col_pad, _MASKED, log_nu)
    u, v, _ = log_scaling(full, num_iters, log_p=log_mu, log_q=log_nu)  # Sinkhorn, batched over B
    return full + u[:, :, None] + v[:, None, :] - norm[:, None, None]


def topk_correspondences(score: jax.Array, row_masks: jax.Array, col_masks: jax.Array, k: int,
                         threshold: float, mutual: bool) -> jax.Array:
    """(B, N, M) bool: entries among the k best of their row (and, ``mutual``, of their column; otherwise of
    either) with score > ``threshold``, on real points (GeoTransformer's fine-matching selection).
    ``score``: (B, N, M) probabilities (exp of the log assignment without its dustbin)."""
    def best_of_rows(s):  # (B, N, M) -> in the top k of its row
        kth = jax.lax.top_k(s, k)[0][..., -1:]
        return s >= kth

    row = best_of_rows(score) & (score > threshold)
    col = jnp.swapaxes(best_of_rows(jnp.swapaxes(score, 1, 2)), 1, 2) & (score > threshold)
    corr = (row & col) if mutual else (row | col)
    return corr & row_masks[:, :, None] & col_masks[:, None, :]


@jax.jit
def register_reference(outputs, patches: jax.Array, lengths: jax.Array, fine_level: int | jax.Array,
                       config: LGRConfig) -> tuple[LGRResult, PatchCorrespondences]:
    """The reference layout's whole test-time estimator for one pair, on device (vmap over pairs):

    coarse matching (:func:`coarse_matches` over the superpoints whose patch holds a point, ``num_coarse``) -> per
    superpoint match, the raw fine features of the two patches, scores f_r . f_s / sqrt(D) ->
    :func:`log_optimal_transport` (``ot_iters``) with the learnable dustbin score ``ot_alpha`` ->
    :func:`topk_correspondences` (``topk``, threshold ``confidence``, ``mutual``) -> :func:`lgr` with one group per
    superpoint match (a group needs 3 correspondences), every correspondence scoring every hypothesis by count,
    ``refinements`` re-weighted steps (the fields of ``config``).

    outputs: ``model.gmonet.Outputs`` of the pair; patches (2, Nc, k), lengths (2, L): the batch's. Returns the
    estimate and the correspondences: (G, k * topk) slots per superpoint match, weight = the assignment
    probability (0 = none)."""
    num_f = lengths[:, fine_level]
    node_ok = outputs.coarse_mask & (patches[:, :, 0] < num_f[:, None])  # a superpoint with a non-empty patch
    ref_nodes, src_nodes, scores = coarse_matches(outputs.coarse_feats[0], outputs.coarse_feats[1], node_ok[0],
                                                  node_ok[1], config.num_coarse)
    matched = scores > 0  # fewer real pairs than num_coarse: the rest are padding
    raw = outputs.fine_feats * outputs.fine_norms[..., None]

    def side(c, nodes):
        idx = patches[c][nodes]  # (G, k)
        mask = (idx < num_f[c]) & matched[:, None]
        idx = jnp.where(mask, idx, 0)
        return outputs.fine_points[c][idx], jnp.where(mask[..., None], raw[c][idx], 0.0), mask

    m = reference_patch_matching(*side(0, ref_nodes), *side(1, src_nodes), config.ot_alpha, topk=config.topk,
                                 threshold=config.confidence, mutual=config.mutual, iters=config.ot_iters)
    res = lgr(m.src, m.ref, m.weights, acceptance_radius=config.acceptance_radius,
              num_refinements=config.refinements)
    return res, PatchCorrespondences(m.src, m.ref, m.weights, ref_nodes, src_nodes, scores)


class PatchMatching(NamedTuple):
    """:func:`reference_patch_matching` of G patch pairs of k points, S = k x top-k slots per pair.

    log_assignment: (G, k + 1, k + 1) with the dustbins; src, ref: (G, S, 3) the selected correspondences;
    weights: (G, S) their probabilities (0 = empty slot, best first); index: (G, S) int32 row x k + column.
    """

    log_assignment: jax.Array
    src: jax.Array
    ref: jax.Array
    weights: jax.Array
    index: jax.Array


def reference_patch_matching(ref_points: jax.Array, ref_feats: jax.Array, ref_mask: jax.Array,
                             src_points: jax.Array, src_feats: jax.Array, src_mask: jax.Array,
                             alpha: float | jax.Array, *, topk: int, threshold: float, mutual: bool, iters: int
                             ) -> PatchMatching:
    """The reference's fine matching on G patch pairs: scores f_r . f_s / sqrt(D) of the raw features (G, k, D)
    -> :func:`log_optimal_transport` with dustbin score ``alpha`` -> :func:`topk_correspondences` -> the selected
    pairs in fixed slots (a row keeps at most ``topk`` entries). Points (G, k, 3), masks (G, k) real points."""
    k = ref_mask.shape[-1]
    sim = jnp.einsum("gnd,gmd->gnm", ref_feats, src_feats) / jnp.sqrt(jnp.float32(ref_feats.shape[-1]))
    log_assign = log_optimal_transport(sim, ref_mask, src_mask, jnp.asarray(alpha, sim.dtype), iters)
    prob = jnp.exp(log_assign[:, :-1, :-1])
    corr = topk_correspondences(prob, ref_mask, src_mask, topk, threshold, mutual)
    w, flat = jax.lax.top_k(jnp.where(corr, prob, 0.0).reshape(-1, k * k), min(k * topk, k * k))  # (G, S)
    g = jnp.arange(flat.shape[0])[:, None]
    return PatchMatching(log_assign, src_points[g, flat % k], ref_points[g, flat // k], w, flat.astype(jnp.int32))
