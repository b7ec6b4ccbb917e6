"""The "consistency" grouping: GMONet's fine features -> seeded groups of length-consistent correspondences for
:func:`lgr.core.lgr` (the default, ``eval.lgr_grouping``).

GMONet's training shapes two things the test-time pipeline uses: the fine features (FGMO) and the overlap
scores. Its superpoint features are trained only through PGMO's partial transport, and a model trained briefly
does not match superpoints reliably, so hypotheses made per coarse match (:func:`lgr.patches.patch_correspondences`, the
reference's layout) inherit the coarse level's errors. This grouping builds the local groups from the fine level
alone, on device and with fixed shapes (one pair; ``jax.vmap`` over pairs):

1. **Candidates**: ``num_candidates`` points of each cloud, drawn in proportion to the predicted overlap (the
   paper's interest-point sampling; fixed seed) or the highest scored; more than a cloud has = every point.
2. **Correspondences**: every candidate's nearest neighbour by cosine similarity among the other cloud's
   candidates (the default: one M x M product) or among all its points, both directions (a mutual pair counted
   once), weight = (1 + cosine) / 2 x both overlap scores.
3. **Seeds**: the correspondences are ranked by their length-consistency degree (how many of a uniform subset of
   the others they agree with, below); the ``num_seeds`` best, spread out by a non-maximum suppression.
4. **Groups**: a rigid motion preserves lengths, so two correct correspondences (r_i, s_i), (r_j, s_j) satisfy
   | |r_i - r_j| - |s_i - s_j| | < tau. Per seed, the ``pool`` best-ranked correspondences that agree with it
   are taken, compatibility inside the pool is counted (how many pool members each member agrees with, among those
   that also agree with the seed: the second-order consistency of SC^2-PCR, Chen et al. 2022), and the
   ``group_size`` best-supported members form the seed's group; weights = that support.
5. :func:`lgr.core.lgr` makes one Kabsch hypothesis per group, scores it on *all* correspondences and refines the
   winner.

Everything is matrix products and top-k: one pair costs O(M^2 D) (matched to all points: O(M N D)) for the
matching, O(C T) for the degrees (T = ``degree_sample``) and O(S D + S K^2) for the groups.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gmonet_jax.registration.lgr.config import LGRConfig
from gmonet_jax.registration.lgr.core import LGRResult, lgr
from gmonet_jax.registration.matching import first_argmax

__all__ = ["Correspondences", "candidate_correspondences", "candidate_indices", "consistency_groups",
           "register_consistency"]


class Correspondences(NamedTuple):
    """Fixed-size correspondences of one pair (C = 2 x candidates; weight 0 = none).

    src, ref: (C, 3) corresponding points (src frame, ref frame); weights: (C,) >= 0.
    """

    src: jax.Array
    ref: jax.Array
    weights: jax.Array


def _unit(feats: jax.Array) -> jax.Array:
    return feats / jnp.maximum(jnp.linalg.norm(feats, axis=1, keepdims=True), 1e-12)


def _masked_similarity(a: jax.Array, a_mask: jax.Array, b: jax.Array, b_mask: jax.Array) -> jax.Array:
    """Unit (P, D), (P,), unit (Q, D), (Q,) -> (P, Q) cosine, less 8 where either row is padding. The mask rides
    in two extra feature columns, so the matrix is written once (no separate masking pass)."""
    pen_a = jnp.where(a_mask, 0.0, -8.0).astype(a.dtype)[:, None]
    pen_b = jnp.where(b_mask, 0.0, -8.0).astype(b.dtype)[:, None]
    one_a, one_b = jnp.ones_like(pen_a), jnp.ones_like(pen_b)
    return jnp.concatenate([a, pen_a, one_a], axis=1) @ jnp.concatenate([b, one_b, pen_b], axis=1).T


def _balanced_chunk(n: int, most: int) -> int:
    """The size of the fewest equal row blocks of at most ``most`` rows that cover ``n`` rows (2000, 512 -> 500)."""
    return -(-n // -(-n // max(most, 1))) if n else 1


def _in_row_blocks(fn, rows: tuple[jax.Array, ...], chunk: int = 512):
    """``fn(*block)`` on equal blocks of at most ``chunk`` rows of the arrays ``rows`` (one leading axis of N),
    one block after another (``lax.map``); the results' leading axes joined back to N. Memory ~ chunk x the rest,
    and blocks of ~500 rows are the fastest on XLA's CPU backend for the distance passes here (one 4000 x 1024
    pass is 2x slower than eight of 500)."""
    n = rows[0].shape[0]
    chunk = _balanced_chunk(n, chunk)
    out = jax.lax.map(lambda b: fn(*b), tuple(_row_blocks(x, chunk) for x in rows))
    return jax.tree.map(lambda y: y.reshape((-1,) + y.shape[2:])[:n], out)


def _row_blocks(x: jax.Array, chunk: int) -> jax.Array:
    """(N, ...) -> (ceil(N / chunk), chunk, ...), the last block padded with zeros (False for masks)."""
    pad = -x.shape[0] % chunk
    return jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)]).reshape((-1, chunk) + x.shape[1:])


def _mutual_argmax(a: jax.Array, a_mask: jax.Array, b: jax.Array, b_mask: jax.Array, chunk: int = 512
                   ) -> tuple[jax.Array, jax.Array]:
    """Unit (P, D), (P,), unit (Q, D), (Q,) -> (each a row's most similar real b row (P,), each b row's most similar
    real a row (Q,)), in equal blocks of at most ``chunk`` of a's rows: memory ~ chunk x Q, not P x Q (it matters
    under vmap), and blocks of ~500 rows are the fastest on XLA's CPU backend (measured: docs/benchmarks-history.md)."""
    p = a.shape[0]
    chunk = _balanced_chunk(p, chunk)

    def block(args):
        rows, rows_mask = args
        sim = _masked_similarity(rows, rows_mask, b, b_mask)  # (chunk, Q)
        return first_argmax(sim, axis=1), first_argmax(sim, axis=0), jnp.max(sim, axis=0)

    row_best, col_arg, col_val = jax.lax.map(block, (_row_blocks(a, chunk), _row_blocks(a_mask, chunk)))
    winner = first_argmax(col_val, axis=0)  # (Q,) the chunk holding each b row's best a row
    col = winner * chunk + jnp.take_along_axis(col_arg, winner[None], axis=0)[0]
    return row_best.reshape(-1)[:p], col


def _nearest(query: jax.Array, support: jax.Array, support_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Unit (Q, D), unit (S, D), (S,) -> (index of the most similar real support row (Q,), its cosine (Q,))."""
    sim = _masked_similarity(query, jnp.ones(query.shape[0], bool), support, support_mask)
    idx = first_argmax(sim, axis=1)
    return idx, jnp.sum(query * support[idx], axis=1)


def candidate_indices(scores: jax.Array, mask: jax.Array, num: int, by: str = "overlap",
                      key: jax.Array | None = None) -> jax.Array:
    """(num,) indices of a cloud's candidates among its (N,) real rows (``num`` <= N, static).

    ``by``: "overlap" - the ``num`` highest scores; "sample" - ``num`` drawn without replacement with probability
    proportional to the score (the protocol's interest-point sampling, by the Gumbel-top-k trick, with ``key``;
    default a fixed key, so the draw is deterministic). Real rows always come before padding; zero-score rows only
    when the positive ones run out."""
    if by == "overlap":
        return jax.lax.top_k(jnp.where(mask, scores, -jnp.inf), num)[1]
    if by == "sample":
        # a concrete key (a fixed seed) is drawn once while tracing, a constant of the compiled function (threefry
        # is not free on XLA's CPU backend); a traced key is drawn in the function as usual
        with jax.ensure_compile_time_eval():
            key = jax.random.PRNGKey(0) if key is None else key
            gumbel = jax.random.gumbel(key, scores.shape, jnp.float32)
        logp = jnp.log(jnp.maximum(scores.astype(jnp.float32), 1e-30))  # zero scores rank after every positive one
        return jax.lax.top_k(jnp.where(mask, logp + gumbel, -jnp.inf), num)[1]
    raise ValueError(f"candidate_by must be 'overlap' or 'sample', got {by!r}")


def candidate_correspondences(ref_points: jax.Array, ref_feats: jax.Array, ref_scores: jax.Array,
                            ref_mask: jax.Array, src_points: jax.Array, src_feats: jax.Array,
                            src_scores: jax.Array, src_mask: jax.Array, num_candidates: int = 1024,
                            candidate_by: str = "overlap", match_to: str = "all", sample_seed: int | jax.Array = 0
                            ) -> Correspondences:
    """Nearest-feature correspondences of each cloud's candidates (steps 1-2).

    The ``num_candidates`` real points of each cloud (:func:`candidate_indices` ``by=candidate_by``) are matched
    to their most similar point (cosine) of the other cloud: with ``match_to="all"`` among *all* its real points
    (a candidate's partner need not be a candidate; cost 2 x M x N x D), with ``match_to="candidates"`` among its
    candidates only (one M x M x D product: the fast setting, docs/benchmarks.md).

    Args: per cloud (N, 3) points, (N, D) features, (N,) scores in [0, 1] (the predicted overlap), (N,) mask of
      real rows; ``num_candidates`` (static) per cloud; ``candidate_by``, ``match_to`` (static) as above;
      ``sample_seed``: the draw of ``candidate_by="sample"``.
    Returns: :class:`Correspondences` with C = 2 x min(num_candidates, N): the ref candidates' matches first,
      then the src candidates' (a src candidate whose match is a ref candidate matched back to it - a mutual pair,
      already in the first half - gets weight 0).
    """
    if match_to not in ("all", "candidates"):
        raise ValueError(f"match_to must be 'all' or 'candidates', got {match_to!r}")
    nr, ns = ref_points.shape[0], src_points.shape[0]
    ref_unit, src_unit = _unit(ref_feats), _unit(src_feats)
    with jax.ensure_compile_time_eval():  # an int seed: the keys (and the draw) are constants of the compiled function
        key_r, key_s = jax.random.split(jax.random.PRNGKey(sample_seed))
    ri = candidate_indices(ref_scores, ref_mask, min(num_candidates, nr), candidate_by, key_r)
    si = candidate_indices(src_scores, src_mask, min(num_candidates, ns), candidate_by, key_s)
    every = ri.shape[0] == nr and si.shape[0] == ns
    if every or match_to == "candidates":  # one similarity matrix, both ways: all points, or candidates only
        if every:
            r2s, s2r = _mutual_argmax(ref_unit, ref_mask, src_unit, src_mask)
            r2s, s2r = r2s[ri], s2r[si]
        else:
            r2s, s2r = _mutual_argmax(ref_unit[ri], ref_mask[ri], src_unit[si], src_mask[si])
            r2s, s2r = si[r2s], ri[s2r]
        cos_r = jnp.sum(ref_unit[ri] * src_unit[r2s], axis=1)
        cos_s = jnp.sum(src_unit[si] * ref_unit[s2r], axis=1)
    else:
        r2s, cos_r = _nearest(ref_unit[ri], src_unit, src_mask)  # (Mr,) into the src cloud
        s2r, cos_s = _nearest(src_unit[si], ref_unit, ref_mask)  # (Ms,) into the ref cloud
    slot = jnp.full((nr,), -1, jnp.int32).at[ri].set(jnp.arange(ri.shape[0], dtype=jnp.int32))
    back = slot[s2r]  # the ref candidate slot of each src candidate's match, -1 when it is no candidate
    mutual = (back >= 0) & (r2s[jnp.maximum(back, 0)] == si)
    w_r = jnp.where(ref_mask[ri] & src_mask[r2s], (1.0 + cos_r) * 0.5 * ref_scores[ri] * src_scores[r2s], 0.0)
    w_s = jnp.where(src_mask[si] & ref_mask[s2r] & ~mutual,
                    (1.0 + cos_s) * 0.5 * src_scores[si] * ref_scores[s2r], 0.0)
    return Correspondences(src=jnp.concatenate([src_points[r2s], src_points[si]]),
                           ref=jnp.concatenate([ref_points[ri], ref_points[s2r]]),
                           weights=jnp.maximum(jnp.concatenate([w_r, w_s]), 0.0))


def _squared_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """(P, 3), (Q, 3) -> (P, Q) squared Euclidean distances, per coordinate: one fused pass without a (P, Q, 3)
    temporary and without the cancellation of |a|^2 + |b|^2 - 2 a.b (a K = 3 matrix product is also slower on XLA's
    CPU backend). The coordinates are read as rows of the transposed points, contiguous: strided columns of (P, 3)
    make the pass 2x slower there."""
    at, bt = a.T, jax.lax.optimization_barrier(b.T)  # b's coordinates materialised as rows, not fused strided
    return sum(jnp.square(at[i][:, None] - bt[i][None, :]) for i in range(3))


def _length_agreement(a_ref: jax.Array, a_src: jax.Array, b_ref: jax.Array, b_src: jax.Array,
                      tau: float) -> jax.Array:
    """(P, 3) x2, (Q, 3) x2 -> (P, Q) bool: the two correspondences preserve their distance within ``tau``:
    |d_r - d_s| < tau, evaluated as d_r^2 + d_s^2 - tau^2 < 2 sqrt(d_r^2 d_s^2) (one square root, not two)."""
    x, y = _squared_distances(a_ref, b_ref), _squared_distances(a_src, b_src)
    return x + y - tau * tau < 2.0 * jnp.sqrt(x * y)


def consistency_degree(corr: Correspondences, tau: float, sample: int = 1024, reference: str = "strided",
                       chunk: int = 512) -> jax.Array:
    """(C,) how many of ``sample`` reference correspondences each correspondence is length-consistent with (0 for
    padding). Correct correspondences agree with every other correct one, wrong ones only by chance, so the
    degree ranks them better than the feature similarity does. ``reference``: the ``sample`` heaviest
    ("heaviest") or every (C / sample)-th ("strided": a uniform subset, not biased toward the heaviest).
    Counted in blocks of at most ``chunk`` rows (:func:`_in_row_blocks`)."""
    c = corr.weights.shape[0]
    valid = corr.weights > 0
    if reference == "strided":
        ref_rows = jnp.arange(0, c, max(c // sample, 1))[:sample]
    else:
        _, ref_rows = jax.lax.top_k(jnp.where(valid, corr.weights, -1.0), min(sample, c))
    b_ref, b_src, b_ok = corr.ref[ref_rows], corr.src[ref_rows], valid[ref_rows]

    def block(a_ref, a_src):
        return jnp.sum(_length_agreement(a_ref, a_src, b_ref, b_src, tau) & b_ok[None], axis=1)

    degree = _in_row_blocks(block, (corr.ref, corr.src), chunk)
    return jnp.where(valid, degree, 0).astype(corr.weights.dtype)


def _first_true(mask: jax.Array, k: int, block: int = 32) -> tuple[jax.Array, jax.Array]:
    """(R, D) bool -> (the positions of each row's first ``k`` True entries, in order (R, k) int32; which of
    those exist (R, k) bool - a row with fewer has its last slots False, at position D - 1).

    The same as ``jax.lax.top_k(jnp.where(mask, v, -1), k)`` for values v >= 0 sorted in descending order (top_k
    puts the lower index first among equal values), without the sort: an inclusive running count per row, then
    a binary search per slot. The count is two matrix products with triangular matrices of ones (within blocks
    of ``block`` columns, then over the blocks; exact: integers below 2^24), which XLA's CPU backend runs on
    every core - its cumsum is a windowed reduction and a log-depth scan gets fused into its producer - and beats
    top_k there (docs/benchmarks-history.md)."""
    r, d = mask.shape
    m = jnp.concatenate([mask, jnp.zeros((r, -d % block), bool)], axis=1).astype(jnp.float32).reshape(r, -1, block)
    nb = m.shape[1]
    inner = m @ jnp.triu(jnp.ones((block, block), jnp.float32))  # (R, nb, block) counts within each block
    before = inner[:, :, -1] @ jnp.triu(jnp.ones((nb, nb), jnp.float32), 1)  # (R, nb) in the blocks before
    counts = (inner + before[:, :, None]).reshape(r, -1)
    targets = jnp.arange(1, k + 1, dtype=jnp.float32)
    pos = jax.vmap(lambda row: jnp.searchsorted(row, targets, side="left", method="scan"))(counts)
    return jnp.minimum(pos, d - 1).astype(jnp.int32), targets[None] <= counts[:, -1:]


def consistency_groups(corr: Correspondences, tau: float, num_seeds: int = 256, pool: int = 64,
                       group_size: int = 16, seed_by: str = "degree", degree_sample: int = 1024,
                       shortlist: int = 2048, seed_spacing: float = 0.0) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Steps 3-4: one group of mutually length-consistent correspondences per seed.

    Args: ``corr`` (C correspondences), ``tau`` the length tolerance (m), static sizes; ``seed_by``: correspondences
      are ranked by :func:`consistency_degree` ("degree", over ``degree_sample``) or by weight; the ``shortlist``
      best ranked are the pools' members, and the seeds are the first ``num_seeds`` of them - with
      ``seed_spacing`` > 0, those whose rank is the largest within that distance (ref frame) come first, so that
      a cluster of well-ranked but wrong matches cannot take every seed.
    Returns: (src (S, g, 3), ref (S, g, 3), weights (S, g)) for :func:`lgr.core.lgr`; a member's weight is the number
      of pool members consistent with both it and the seed (0 for padding and for members that disagree with the
      seed).
    """
    c = corr.weights.shape[0]
    shortlist = min(shortlist, c)
    num_seeds, pool = min(num_seeds, shortlist), min(pool, shortlist)
    group_size = min(group_size, pool)
    valid = corr.weights > 0
    rank = consistency_degree(corr, tau, degree_sample) if seed_by == "degree" else corr.weights
    rank, keep = jax.lax.top_k(jnp.where(valid, rank, -1.0), shortlist)  # best first
    s_src, s_ref, s_ok = corr.src[keep], corr.ref[keep], valid[keep]
    seeds = jnp.arange(num_seeds)
    if seed_spacing > 0:  # seeds = local maxima of the rank within seed_spacing (ref frame) first, then the rest
        neighbour_rank = jnp.where(s_ok, rank, -1.0)

        def block(r, p):
            near = _squared_distances(p, s_ref) < seed_spacing * seed_spacing
            return r >= jnp.max(jnp.where(near, neighbour_rank[None], -1.0), axis=1)

        peak = _in_row_blocks(block, (rank, s_ref))
        _, seeds = jax.lax.top_k(jnp.where(peak & s_ok, 1.0, 0.0) * (rank.max() + 1.0) + rank, num_seeds)
    agree = _length_agreement(s_ref[seeds], s_src[seeds], s_ref, s_src, tau) & s_ok[None]  # (S, D)
    # each seed's pool: the best ranked shortlisted correspondences that agree with it (itself included); the
    # shortlist is in rank order (best first, ties by position), so these are the first ones that agree
    members, in_pool = _first_true(agree, pool)  # (S, pool) x2

    def one(seed_ok, in_pool, members):
        local = _length_agreement(s_ref[members], s_src[members], s_ref[members], s_src[members], tau)
        local = local & in_pool[:, None] & in_pool[None, :]
        support = jnp.sum(local, axis=1).astype(corr.weights.dtype)  # members agreeing with both it and the seed
        support = jnp.where(in_pool & seed_ok, support, 0.0)
        top, pick = jax.lax.top_k(support, group_size)
        chosen = members[pick]
        return s_src[chosen], s_ref[chosen], top

    return jax.vmap(one)(s_ok[seeds], in_pool, members)


@jax.jit
def register_consistency(outputs, config: LGRConfig) -> tuple[LGRResult, Correspondences]:
    """GMONet's outputs for one pair -> LGR estimate from seeded consistency groups (device only; vmap over pairs).

    outputs: ``model.gmonet.Outputs`` of the pair (fine level); config: steps 1-2 read ``candidates``,
    ``candidate_by``, ``match_to``, ``sample_seed``; steps 3-4 ``seeds``, ``pool``, ``group_size``, ``seed_by``,
    ``degree_sample``, ``shortlist``, ``seed_spacing`` with the length tolerance tau = ``acceptance_radius``; step 5
    ``acceptance_radius`` and ``refinements``. The hypotheses are scored and refined on all correspondences.
    """
    corr = candidate_correspondences(
        outputs.fine_points[0], outputs.fine_feats[0], outputs.fine_overlap[0], outputs.fine_mask[0],
        outputs.fine_points[1], outputs.fine_feats[1], outputs.fine_overlap[1], outputs.fine_mask[1],
        config.candidates, config.candidate_by, config.match_to, config.sample_seed)
    gs, gr, gw = consistency_groups(corr, config.acceptance_radius, config.seeds, config.pool, config.group_size,
                                    config.seed_by, config.degree_sample, config.shortlist, config.seed_spacing)
    res = lgr(gs, gr, gw, acceptance_radius=config.acceptance_radius, num_refinements=config.refinements,
              corr=(corr.src, corr.ref, corr.weights))
    return res, corr
