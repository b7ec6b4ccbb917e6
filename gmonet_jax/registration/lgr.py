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

from gmonet_jax.solvers.core import log_scaling
from gmonet_jax.solvers.sinkhorn import sinkhorn

__all__ = ["LGRResult", "PatchCorrespondences", "PatchMatching", "coarse_matches", "lgr", "log_optimal_transport",
           "patch_correspondences", "reference_patch_matching", "register_outputs", "register_reference",
           "squared_residuals", "to_transform", "topk_correspondences", "weighted_kabsch"]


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
        when they are not the groups' own (groups that overlap, e.g. ``registration.consistency``).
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


@partial(jax.jit, static_argnames=("num_coarse", "num_refinements", "iters", "verification"))
def register_outputs(outputs, patches: jax.Array, lengths: jax.Array, fine_level: int | jax.Array,
                     num_coarse: int = 128, acceptance_radius: float = 0.1, temperature: float = 0.1,
                     iters: int = 10, num_refinements: int = 5, verification: int | None = 4096
                     ) -> tuple[LGRResult, PatchCorrespondences]:
    """GMONet's outputs for one pair -> LGR estimate (device only; vmap over pairs).

    outputs: ``model.gmonet.Outputs`` of the pair; patches: (2, Nc, k) the batch's superpoint patches; lengths:
    (2, L) the batch's real counts; fine_level: the level of ``outputs.fine_*``.
    """
    ref_nodes, src_nodes, scores = coarse_matches(outputs.coarse_feats[0], outputs.coarse_feats[1],
                                                  outputs.coarse_mask[0], outputs.coarse_mask[1], num_coarse)
    corr = patch_correspondences(
        outputs.fine_points[0], outputs.fine_feats[0], outputs.fine_overlap[0], patches[0],
        outputs.fine_points[1], outputs.fine_feats[1], outputs.fine_overlap[1], patches[1],
        ref_nodes, src_nodes, scores, lengths[0, fine_level], lengths[1, fine_level], temperature, iters)
    res = lgr(corr.src, corr.ref, corr.weights, acceptance_radius=acceptance_radius,
              num_refinements=num_refinements, verification=verification)
    return res, corr


# ---------------------------------------------------------------------------------------------------------------
# The reference layout's fine matching (GeoTransformer): learnable log-domain OT with a dustbin on every patch
# pair, top-k selection with a confidence threshold, then LGR scored by inlier counts.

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


@partial(jax.jit, static_argnames=("num_coarse", "topk", "mutual", "iters", "num_refinements", "dual_normalization"))
def register_reference(outputs, patches: jax.Array, lengths: jax.Array, fine_level: int | jax.Array,
                       alpha: float | jax.Array, *, num_coarse: int = 256, topk: int = 3, threshold: float = 0.05,
                       mutual: bool = True, iters: int = 100, acceptance_radius: float = 0.1,
                       num_refinements: int = 5, dual_normalization: bool = True
                       ) -> tuple[LGRResult, PatchCorrespondences]:
    """The reference layout's whole test-time estimator for one pair, on device (vmap over pairs):

    coarse matching (:func:`coarse_matches` over the superpoints whose patch holds a point) -> per superpoint
    match, the raw fine features of the two patches, scores f_r . f_s / sqrt(D) -> :func:`log_optimal_transport`
    with the learnable dustbin score ``alpha`` -> :func:`topk_correspondences` (``topk``, ``threshold``,
    ``mutual``) -> :func:`lgr` with one group per superpoint match (a group needs 3 correspondences), every
    correspondence scoring every hypothesis by count, ``num_refinements`` re-weighted steps.

    outputs: ``model.gmonet.Outputs`` of the pair; patches (2, Nc, k), lengths (2, L): the batch's. Returns the
    estimate and the correspondences: (G, k * topk) slots per superpoint match, weight = the assignment
    probability (0 = none)."""
    num_f = lengths[:, fine_level]
    node_ok = outputs.coarse_mask & (patches[:, :, 0] < num_f[:, None])  # a superpoint with a non-empty patch
    ref_nodes, src_nodes, scores = coarse_matches(outputs.coarse_feats[0], outputs.coarse_feats[1], node_ok[0],
                                                  node_ok[1], num_coarse, dual_normalization)
    matched = scores > 0  # fewer real pairs than num_coarse: the rest are padding
    raw = outputs.fine_feats * outputs.fine_norms[..., None]

    def side(c, nodes):
        idx = patches[c][nodes]  # (G, k)
        mask = (idx < num_f[c]) & matched[:, None]
        idx = jnp.where(mask, idx, 0)
        return outputs.fine_points[c][idx], jnp.where(mask[..., None], raw[c][idx], 0.0), mask

    m = reference_patch_matching(*side(0, ref_nodes), *side(1, src_nodes), alpha, topk=topk, threshold=threshold,
                                 mutual=mutual, iters=iters)
    res = lgr(m.src, m.ref, m.weights, acceptance_radius=acceptance_radius, num_refinements=num_refinements)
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
