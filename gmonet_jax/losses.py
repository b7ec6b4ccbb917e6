"""GMONet's four loss terms (paper Sec. III-G), each a pure function of one pair.

Total (paper): ``L = lambda_c (L_coc + L_cpgm) + lambda_f (L_mbm + L_o)``. Every term is masked (padding never
contributes) and returns ``(value, count)``; a term with nothing to supervise (no positives, no valid subsets,
no overlap) is exactly 0 with count 0, never NaN, so metrics can say that it was empty.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from gmonet_jax.config import LossConfig

_EPS = 1e-6


def _masked_mean(values: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean of ``values`` over ``mask`` and the count; 0 when the mask is empty."""
    count = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0), count


def pairwise_feature_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """(N, D), (M, D) -> (N, M) Euclidean distances; sqrt guarded so gradients stay finite at 0."""
    sq = jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * a @ b.T
    sq = jnp.maximum(sq, 0.0)
    safe = jnp.where(sq > 1e-12, sq, 1.0)
    return jnp.where(sq > 1e-12, jnp.sqrt(safe), 0.0)


def overlap_aware_circle_loss(
    ref_feats: jax.Array,
    src_feats: jax.Array,
    patch_overlap: jax.Array,
    ref_mask: jax.Array,
    src_mask: jax.Array,
    cfg: LossConfig,
    ref_points: jax.Array | None = None,
    src_points_in_ref: jax.Array | None = None,
    key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Coarse overlap-aware circle loss L_coc (paper Sec. III-G, first equation).

    Pairs with patch overlap > ``circle_pos_threshold`` are positives, weighted by sqrt(overlap); pairs with
    zero overlap are negatives; the rest are ignored. With ``cfg.circle_pos_radius`` (r_p) a positive must also
    lie within r_p of its anchor, with ``cfg.circle_neg_radius`` (r_n) a negative beyond r_n (the paper's
    xi_p, xi_n; distances of the superpoints under the GT transform). Per anchor (rows: ref superpoints,
    columns: src superpoints) the loss is ``softplus(LSE_pos + LSE_neg) / log_scale`` with circle-loss
    self-paced weights (held constant in the gradient), averaged over anchors that have both a positive and a
    negative - all of them, or ``cfg.circle_anchors`` (n_p) drawn at random per side; rows and columns are
    averaged.

    Args:
      ref_feats: (Nr, D) superpoint features of the ref cloud. src_feats: (Ns, D).
      patch_overlap: (Nr, Ns) GT patch overlap ratios.
      ref_mask: (Nr,) bool, src_mask: (Ns,) bool real superpoints.
      ref_points: (Nr, 3), src_points_in_ref: (Ns, 3) superpoints in the ref frame (needed for r_p, r_n).
      key: PRNG key (needed for n_p > 0).
    Returns: (loss, number of anchors used).
    """
    valid = ref_mask[:, None] & src_mask[None, :]
    pos = valid & (patch_overlap > cfg.circle_pos_threshold)
    neg = valid & (patch_overlap <= 0.0)
    if cfg.circle_pos_radius is not None or cfg.circle_neg_radius is not None:
        if ref_points is None or src_points_in_ref is None:
            raise ValueError("loss.circle_pos_radius / circle_neg_radius need the superpoints (ref_points, "
                             "src_points_in_ref)")
        xyz = pairwise_feature_distance(ref_points, src_points_in_ref)  # (Nr, Ns) metres
        if cfg.circle_pos_radius is not None:
            pos = pos & (xyz < cfg.circle_pos_radius)
        if cfg.circle_neg_radius is not None:
            neg = neg & (xyz > cfg.circle_neg_radius)
    dist = pairwise_feature_distance(ref_feats, src_feats)  # (Nr, Ns)
    return circle_loss(dist, pos, neg, jnp.sqrt(jnp.where(pos, patch_overlap, 0.0)), cfg, cfg.circle_anchors, key)


def circle_loss(dist: jax.Array, pos: jax.Array, neg: jax.Array, pos_scale: jax.Array, cfg: LossConfig,
                anchors: int = 0, key: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """The circle loss of a feature-distance matrix, both ways (rows, then columns, as anchors).

    Per anchor ``softplus(LSE_pos + LSE_neg) / log_scale`` with circle-loss self-paced weights (held constant in
    the gradient; a positive's weight also scaled by ``pos_scale``), averaged over the anchors that have both a
    positive and a negative - all of them, or ``anchors`` drawn at random per side (0: all); rows and columns
    are averaged.

    Args:
      dist: (N, M) feature distances. pos, neg: (N, M) bool positive / negative pairs (disjoint).
      pos_scale: (N, M) weight of each positive (1: the plain circle loss).
      key: PRNG key (needed for ``anchors`` > 0).
    Returns: (loss, number of anchors used).
    """
    if anchors and key is None:
        raise ValueError("a circle loss over sampled anchors (loss.circle_anchors > 0) needs a PRNG key")
    keys = jax.random.split(key, 2) if anchors else (None, None)
    pos_w = jax.lax.stop_gradient(jnp.maximum(dist - cfg.circle_pos_optimal, 0.0) * pos_scale)
    neg_w = jax.lax.stop_gradient(jnp.maximum(cfg.circle_neg_optimal - dist, 0.0))
    gamma = cfg.circle_log_scale
    neg_inf = jnp.finfo(dist.dtype).min
    pos_logits = jnp.where(pos, gamma * (dist - cfg.circle_pos_margin) * pos_w, neg_inf)
    neg_logits = jnp.where(neg, gamma * (cfg.circle_neg_margin - dist) * neg_w, neg_inf)

    def one_side(pl, nl, pm, nm, k):
        used = jnp.any(pm, -1) & jnp.any(nm, -1)
        if anchors and anchors < used.shape[0]:
            used = used & _random_subset(k, used, anchors)
        lse_p = jax.nn.logsumexp(jnp.where(used[:, None], pl, 0.0), axis=-1)
        lse_n = jax.nn.logsumexp(jnp.where(used[:, None], nl, 0.0), axis=-1)
        per_anchor = jax.nn.softplus(lse_p + lse_n) / gamma
        return _masked_mean(per_anchor, used)

    row, n_row = one_side(pos_logits, neg_logits, pos, neg, keys[0])
    col, n_col = one_side(pos_logits.T, neg_logits.T, pos.T, neg.T, keys[1])
    n = n_row + n_col
    both = (n_row > 0) & (n_col > 0)
    loss = jnp.where(both, 0.5 * (row + col), row + col)  # one empty side contributes 0
    return loss, n


def fine_circle_loss(
    key: jax.Array,
    ref_feats: jax.Array,
    src_feats: jax.Array,
    ref_points: jax.Array,
    src_points_in_ref: jax.Array,
    corr: jax.Array,
    corr_mask: jax.Array,
    cfg: LossConfig,
) -> tuple[jax.Array, jax.Array]:
    """Fine-level circle loss L_c (the paper's commented-out fine loss: L_coc without the overlap weight).

    ``cfg.fine_circle_points`` GT correspondences are drawn at random; their ref points (rows) and src points
    (columns) form an (n, n) problem in which a pair is positive when its points lie within
    ``cfg.fine_circle_pos_radius`` of each other under the GT transform and negative beyond
    ``cfg.fine_circle_neg_radius`` (the rest ignored) - Predator's sampling. The circle loss of
    :func:`circle_loss` with every positive weighted 1. This project's baseline for the fine features where the
    ablation switches L_mbm off (docs/interpretation.md, "Ablation baseline").

    Args:
      key: PRNG key. ref_feats: (Nr, D), src_feats: (Ns, D) fine features.
      ref_points: (Nr, 3); src_points_in_ref: (Ns, 3) the src fine points under the GT transform.
      corr: (C, 2) int32 GT pairs (ref index, src index), padded; corr_mask: (C,) bool.
    Returns: (loss, number of anchors used); 0 with count 0 when the pair has no GT correspondence.
    """
    n = min(cfg.fine_circle_points, corr.shape[0])
    picked = _random_subset(key, corr_mask, n)  # (C,) bool, min(n, real) of the real rows
    idx = jax.lax.top_k(picked.astype(jnp.int32) * 2 + corr_mask.astype(jnp.int32), n)[1]  # picked rows first
    taken = picked[idx]
    ri = jnp.clip(corr[idx, 0], 0, ref_feats.shape[0] - 1)
    si = jnp.clip(corr[idx, 1], 0, src_feats.shape[0] - 1)
    xyz = pairwise_feature_distance(ref_points[ri], src_points_in_ref[si])
    real = taken[:, None] & taken[None, :]
    pos = real & (xyz < cfg.fine_circle_pos_radius)
    neg = real & (xyz > cfg.fine_circle_neg_radius)
    dist = pairwise_feature_distance(ref_feats[ri], src_feats[si])
    return circle_loss(dist, pos, neg, jnp.ones_like(dist), cfg)


def _random_subset(key: jax.Array, candidates: jax.Array, num: int) -> jax.Array:
    """(N,) bool: ``num`` of the True entries of ``candidates`` drawn uniformly without replacement (all of
    them when there are fewer)."""
    u = jnp.where(candidates, jax.random.uniform(key, candidates.shape), -1.0)
    thresh = jax.lax.top_k(u, num)[0][-1]
    return candidates & (u >= thresh)


def superpoint_match_labels(
    patch_overlap: jax.Array, ref_mask: jax.Array, src_mask: jax.Array, threshold: float
) -> tuple[jax.Array, jax.Array]:
    """GT of the PGMO matching scores: a superpoint has a patch partner with overlap > threshold."""
    pos = (patch_overlap > threshold) & ref_mask[:, None] & src_mask[None, :]
    return jnp.any(pos, axis=1) & ref_mask, jnp.any(pos, axis=0) & src_mask


def transported_mass(patch_overlap, ref_mask, src_mask, threshold: float, floor: float = 0.05) -> jax.Array:
    """PGMO mass s (paper Sec. III-D): fraction of superpoints with a GT patch partner, min of both sides.

    Clamped to [floor, 1] so a pair without overlap still gives a well-posed (small) partial problem.
    """
    ref_lab, src_lab = superpoint_match_labels(patch_overlap, ref_mask, src_mask, threshold)
    fr = jnp.sum(ref_lab) / jnp.maximum(jnp.sum(ref_mask), 1)
    fs = jnp.sum(src_lab) / jnp.maximum(jnp.sum(src_mask), 1)
    return jnp.clip(jnp.minimum(fr, fs), floor, 1.0)


def _bce_prob(prob: jax.Array, label: jax.Array) -> jax.Array:
    p = jnp.clip(prob, _EPS, 1.0 - _EPS)
    return -(label * jnp.log(p) + (1.0 - label) * jnp.log1p(-p))


def partial_matching_loss(
    row_scores: jax.Array,
    col_scores: jax.Array,
    ref_labels: jax.Array,
    src_labels: jax.Array,
    ref_mask: jax.Array,
    src_mask: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Coarse partial graph matching loss L_cpgm: BCE of PGMO scores vs labels, mean of both directions.

    Args: row_scores (Nr,), col_scores (Ns,) in [0, 1]; labels (Nr,), (Ns,) bool; masks (Nr,), (Ns,) bool.
    """
    lr, nr = _masked_mean(_bce_prob(row_scores, ref_labels.astype(row_scores.dtype)), ref_mask)
    lc, nc = _masked_mean(_bce_prob(col_scores, src_labels.astype(col_scores.dtype)), src_mask)
    return 0.5 * (lr + lc), nr + nc


def minibatch_matching_loss(
    plans: jax.Array, valid: jax.Array, node_mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Fine mini-batch graph matching loss L_mbm on K subsets of m GT correspondence pairs.

    Subset k pairs ref point i with src point i, so its GT assignment is the identity. Direction P: each
    row of the plan normalised to a distribution over src points (the matching score of ref point i is
    its diagonal entry); direction Q: columns likewise. BCE against the identity with positives (diagonal)
    and negatives (off-diagonal) averaged separately, so the m-1 negatives per row do not drown the
    positive. See docs/interpretation.md.

    Args:
      plans: (K, m, m) non-negative plans. valid: (K,) bool, subsets that were really sampled.
      node_mask: (K, m) bool positions of a subset that hold a real pair (None: all).
    Returns: (loss, number of valid subsets).
    """
    k, m = plans.shape[0], plans.shape[-1]
    node_mask = jnp.ones((k, m), bool) if node_mask is None else node_mask
    eye = jnp.eye(m, dtype=bool)

    def one_direction(p, nm):  # p: (m, m); rows are normalised to the matching distribution
        pair = nm[:, None] & nm[None, :]
        p = jnp.where(pair, p, 0.0)
        p = p / jnp.maximum(jnp.sum(p, -1, keepdims=True), _EPS)
        bce = _bce_prob(p, eye.astype(p.dtype))
        pos, _ = _masked_mean(bce, eye & pair)
        neg, _ = _masked_mean(bce, ~eye & pair)
        return pos + neg

    per_subset = jax.vmap(lambda p, nm: 0.5 * (one_direction(p, nm) + one_direction(p.T, nm)))(plans, node_mask)
    return _masked_mean(per_subset, valid)


def overlap_loss(logits: jax.Array, labels: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Fine overlap loss L_o: BCE of fine overlap logits vs GT overlap labels, masked mean over both clouds.

    Args: logits (2, Nf), labels (2, Nf) in {0, 1}, mask (2, Nf) bool.
    """
    bce = optax.sigmoid_binary_cross_entropy(logits, labels.astype(logits.dtype))
    per_cloud = [_masked_mean(bce[c], mask[c]) for c in range(logits.shape[0])]
    loss = sum(v for v, _ in per_cloud) / len(per_cloud)
    return loss, sum(n for _, n in per_cloud)


def term_weight(step: jax.Array | int, term: str, cfg: LossConfig) -> jax.Array:
    """Weight of graph-matching term ``term`` ("pgm" | "mbm") at optimizer step ``step`` (0-based): 0 during its
    ``<term>_warmup_steps``, then a linear ramp over ``<term>_ramp_steps`` to ``<term>_weight`` (that weight from
    the first step when both are 0: the paper's constant weight for the default 1)."""
    warmup, ramp, weight = (getattr(cfg, f"{term}_{k}") for k in ("warmup_steps", "ramp_steps", "weight"))
    t = jnp.asarray(step, jnp.float32) - warmup
    if ramp == 0:
        return weight * (t >= 0).astype(jnp.float32)
    return weight * jnp.clip((t + 1.0) / ramp, 0.0, 1.0)


def is_scheduled(term: str, cfg: LossConfig) -> bool:
    """Whether ``term``'s weight changes with the step or is 0 (else it is the constant ``<term>_weight`` > 0)."""
    return bool(getattr(cfg, f"{term}_warmup_steps") or getattr(cfg, f"{term}_ramp_steps")
                or getattr(cfg, f"{term}_weight") == 0)


def combine(circle, pgm, mbm, overlap, cfg: LossConfig, w_pgm: jax.Array | float = 1.0,
            w_mbm: jax.Array | float = 1.0, fine_circle: jax.Array | float = 0.0) -> jax.Array:
    """Paper total: lambda_c (L_coc + w_pgm L_cpgm) + lambda_f (w_mbm L_mbm + L_o), with per-term switches;
    ``w_*`` are the graph-matching terms' weights of :func:`term_weight` (1: the paper's). With
    ``cfg.use_fine_circle`` the fine circle loss L_c joins the fine part (the ablation's baseline)."""
    zero = jnp.zeros(())
    coarse = (circle if cfg.use_circle else zero) + (w_pgm * pgm if cfg.use_pgm else zero)
    fine = ((w_mbm * mbm if cfg.use_mbm else zero) + (overlap if cfg.use_overlap else zero)
            + (fine_circle if cfg.use_fine_circle else zero))
    return cfg.lambda_c * coarse + cfg.lambda_f * fine


def coarse_matching_precision(
    ref_feats: jax.Array, src_feats: jax.Array, patch_overlap: jax.Array, ref_mask: jax.Array,
    src_mask: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Validation metric: share of ref superpoints (with a GT partner) whose feature-nearest src superpoint
    has GT patch overlap > 0."""
    dist = pairwise_feature_distance(ref_feats, src_feats)
    dist = jnp.where(src_mask[None, :], dist, jnp.inf)
    nn = jnp.argmin(dist, axis=1)
    hit = jnp.take_along_axis(patch_overlap, nn[:, None], axis=1)[:, 0] > 0
    has_partner = jnp.any((patch_overlap > 0) & src_mask[None, :], axis=1) & ref_mask
    return _masked_mean(hit.astype(jnp.float32), has_partner)
