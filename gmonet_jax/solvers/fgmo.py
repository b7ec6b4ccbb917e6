"""FGMO: mini-batch full graph matching on fine points (paper Sec. III-F, Eq. (pgmp) and Definition 1).

Per subset of m corresponding points the problem is

    min_{Gamma in Pi}  w / m * ||C^P - Gamma C^Q Gamma^T||_F^2 + <C^PQ, Gamma>,

with Pi the sub-doubly-stochastic polytope {Gamma >= 0, Gamma 1 <= 1, Gamma^T 1 <= 1} of the paper
(``polytope="sub"``) or the doubly-stochastic one (``polytope="full"``; every sampled node has a partner). The
paper names a "reduced path following" solver without details; we use a differentiable continuation (documented
in docs/interpretation.md): entropic mirror descent whose entropic weight eps_n decreases geometrically from
``epsilon_start`` to ``epsilon`` (the path from a smooth, nearly convex problem to the sharp one),

    Gamma^{n+1} = Proj^KL_Pi( Gamma^n^{mix} * exp(-grad J(Gamma^n) / eps_n) ),

where ``mix = 0`` is softassign / graduated assignment (Gold & Rangarajan 1996) and ``mix = 1`` the proximal
(KL) step; the projection is ``num_inner`` log-domain Sinkhorn / Dykstra steps with duals carried across outer
steps. The mini-batch driver :func:`fgmo_minibatch` samples K subsets of m GT correspondence pairs and solves
them in one batched call (vmap on accelerators, lax.map on CPU).

Public API: :class:`FGMOProblem`, :class:`FGMOOutput`, :class:`FGMOMiniBatch`, :func:`fgmo_problem`,
:func:`fgmo_solve` (jit-able core), :func:`solve` / :func:`solve_batch` (the validating jitted front end, from
:func:`core.make_front_end`), :func:`fgmo_minibatch`, :func:`fgmo_objective`, :func:`sample_subsets`,
:func:`average_plan`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gmonet_jax.config import FGMOConfig
from gmonet_jax.solvers import costs
from gmonet_jax.solvers._common import NEG, problem_checker, resolve_batch_method
from gmonet_jax.solvers.core import (
    batch_map,
    epsilon_schedule,
    log_scaling,
    make_front_end,
    round_to_polytope,
    scale_down,
)

_DEFAULT = FGMOConfig()

__all__ = [
    "FGMOProblem",
    "FGMOOutput",
    "FGMOMiniBatch",
    "fgmo_problem",
    "fgmo_solve",
    "solve",
    "solve_batch",
    "fgmo_objective",
    "sample_subsets",
    "fgmo_minibatch",
    "average_plan",
]


class FGMOProblem(NamedTuple):
    """One full graph-matching problem on m (padded) nodes per graph.

    Attributes:
      cost_pq: (N, M) inter-graph cost C^PQ.
      cost_p: (N, N) symmetric intra-graph affinity C^P.
      cost_q: (M, M) symmetric intra-graph affinity C^Q.
      row_mask: (N,) bool, False for padded nodes (they get zero mass).
      col_mask: (M,) bool.
    """

    cost_pq: jnp.ndarray
    cost_p: jnp.ndarray
    cost_q: jnp.ndarray
    row_mask: jnp.ndarray
    col_mask: jnp.ndarray


class FGMOOutput(NamedTuple):
    """Result of :func:`fgmo_solve`.

    Attributes:
      plan: (N, M) soft assignment in the polytope (zero on padded nodes).
      row_scores: (N,) Gamma 1 in [0, 1] (matching scores). col_scores: (M,) Gamma^T 1.
      objective: () J(plan). objectives: (num_outer,) J of the iterate entering each outer step.
      marginal_error: () max violation of Gamma 1 <= 1, Gamma^T 1 <= 1 (and = 1 for "full") on valid nodes.
      pre_round_error: () the same before the final exact repair (how far the Sinkhorn steps were).
      num_iterations: () outer steps run.
    """

    plan: jnp.ndarray
    row_scores: jnp.ndarray
    col_scores: jnp.ndarray
    objective: jnp.ndarray
    objectives: jnp.ndarray
    marginal_error: jnp.ndarray
    pre_round_error: jnp.ndarray
    num_iterations: jnp.ndarray


def fgmo_problem(cost_pq, cost_p, cost_q, row_mask=None, col_mask=None) -> FGMOProblem:
    """Build an :class:`FGMOProblem` (masks default to all valid). Shapes as in the class docstring."""
    n, m = cost_pq.shape
    rm = jnp.ones((n,), bool) if row_mask is None else jnp.asarray(row_mask, bool)
    cm = jnp.ones((m,), bool) if col_mask is None else jnp.asarray(col_mask, bool)
    return FGMOProblem(cost_pq, cost_p, cost_q, rm, cm)


def _quad_scale(problem: FGMOProblem, config: FGMOConfig):
    n_valid = jnp.minimum(jnp.sum(problem.row_mask), jnp.sum(problem.col_mask))
    return config.quad_weight / jnp.maximum(n_valid, 1).astype(problem.cost_pq.dtype)


def fgmo_objective(plan, problem: FGMOProblem, config: FGMOConfig = _DEFAULT):
    """J(Gamma) = w / m ||C^P - Gamma C^Q Gamma^T||_F^2 + <C^PQ, Gamma> (Eq. (pgmp), squared norm)."""
    valid = problem.row_mask[:, None] & problem.row_mask[None, :]
    res = jnp.where(valid, problem.cost_p - plan @ problem.cost_q @ plan.T, 0.0)
    return _quad_scale(problem, config) * jnp.sum(res * res) + jnp.sum(problem.cost_pq * plan)


def fgmo_solve(problem: FGMOProblem, config: FGMOConfig = _DEFAULT) -> FGMOOutput:
    """Solve one full graph-matching problem by entropic continuation (jit/vmap/grad-able core).

    Args: problem with cost_pq (N, M), cost_p (N, N), cost_q (M, M), masks (N,), (M,). Returns FGMOOutput.
    """
    if config.polytope not in ("sub", "full"):
        raise ValueError(f"FGMOConfig.polytope must be 'sub' or 'full', got {config.polytope!r}")
    cpq, cp, cq = problem.cost_pq, problem.cost_p, problem.cost_q
    rm, cm = problem.row_mask, problem.col_mask
    dt = cpq.dtype
    m = cpq.shape[1]
    valid = rm[:, None] & cm[None, :]
    rvalid2 = rm[:, None] & rm[None, :]
    w = _quad_scale(problem, config)
    cap = jnp.where(config.polytope == "sub", 0.0, jnp.inf)  # duals f, g <= cap (0: inequality constraints)
    n_valid = jnp.maximum(jnp.minimum(jnp.sum(rm), jnp.sum(cm)), 1).astype(dt)
    log_plan0 = jnp.where(valid, -jnp.log(n_valid), NEG)  # uniform 1/m on the valid block

    def project(logk, num_iters, g=None):  # Sinkhorn ("full") / Dykstra ("sub") steps to unit marginals
        f, g, _ = log_scaling(logk, num_iters, g, row_valid=rm, col_valid=cm, cap=cap)
        return f, g

    def outer(carry, eps):
        log_plan, g = carry
        plan = jnp.exp(log_plan)
        pq = plan @ cq  # (N, M)
        res = jnp.where(rvalid2, cp - pq @ plan.T, 0.0)  # (N, N)
        obj = w * jnp.sum(res * res) + jnp.sum(cpq * plan)
        grad = cpq - 4.0 * w * (res @ pq)  # d J / d Gamma (C^P, C^Q, res symmetric)
        logk = jnp.where(valid, config.proximal_mix * log_plan - grad / eps, NEG)
        if not config.warm_start:
            g = jnp.zeros_like(g)
        f, g = project(logk, config.num_inner, g)
        log_plan = jnp.where(valid, logk + f[:, None] + g[None, :], NEG)
        return (log_plan, g), obj

    eps_sched = epsilon_schedule(config.epsilon, config.epsilon_start, config.num_outer, dt)
    (log_plan, g), objectives = jax.lax.scan(outer, (log_plan0, jnp.zeros((m,), dt)), eps_sched)
    # Finish the projection of the last kernel: the plan is exp(logk + f + g); re-run Sinkhorn on it from the
    # identity duals (log_plan already contains the last f, g), so only the residual scaling is computed.
    logk = log_plan
    f, g = project(logk, config.num_final)
    plan = jnp.where(valid, jnp.exp(logk + f[:, None] + g[None, :]), 0.0)
    # The last Sinkhorn step leaves columns exact and rows within the Sinkhorn tolerance (which can be loose for a
    # very peaked kernel: tiny eps or huge costs). Repair exactly: "sub" scales rows/columns down to <= 1; "full"
    # then adds the missing mass as a rank-one term (core.round_to_polytope with p = q = 1, s = m).
    def violation(pl):
        r, c = jnp.sum(pl, axis=1), jnp.sum(pl, axis=0)
        if config.polytope == "full":
            return jnp.maximum(jnp.max(jnp.where(rm, jnp.abs(r - 1), 0.0)), jnp.max(jnp.where(cm, jnp.abs(c - 1), 0.0)))
        return jnp.maximum(jnp.maximum(jnp.max(jnp.where(rm, r - 1, 0.0)), jnp.max(jnp.where(cm, c - 1, 0.0))), 0.0)

    pre = violation(plan)
    ones_r, ones_c = rm.astype(dt), cm.astype(dt)
    if config.polytope == "full":
        plan = round_to_polytope(plan, ones_r, ones_c, n_valid)
    else:
        plan = scale_down(plan, 1.0, 1.0)
    r, c = jnp.sum(plan, axis=1), jnp.sum(plan, axis=0)
    return FGMOOutput(
        plan=plan,
        row_scores=jnp.clip(r, 0.0, 1.0),
        col_scores=jnp.clip(c, 0.0, 1.0),
        objective=fgmo_objective(plan, problem, config),
        objectives=objectives,
        marginal_error=violation(plan),
        pre_round_error=pre,
        num_iterations=jnp.asarray(config.num_outer, jnp.int32),
    )


_validate = problem_checker({"row_mask": "n", "col_mask": "m"}, finite=("cost_pq", "cost_p", "cost_q"))


_front = make_front_end(fgmo_solve, _validate, FGMOConfig)
solve, solve_batch = _front.solve, _front.solve_batch


class FGMOMiniBatch(NamedTuple):
    """Result of :func:`fgmo_minibatch` (K subsets of m GT correspondence pairs).

    Attributes:
      plans: (K, m, m) per-subset plans; row a <-> ref point ref_indices[k, a], column b <-> src point
        src_indices[k, b]. The GT assignment of every subset is the identity on its valid positions.
      ref_indices: (K, m) int32 fine ref point indices (clamped to [0, N_ref); see node_mask).
      src_indices: (K, m) int32 fine src point indices.
      corr_indices: (K, m) int32 rows of ``corr`` that were sampled.
      node_mask: (K, m) bool, False for positions filled from padding (fewer than m valid pairs).
      subset_valid: (K,) bool, subsets with at least ``config.min_pairs`` valid pairs; use it to mask losses.
      targets: (K, m, m) float GT assignment (identity masked by node_mask).
      ref_scores: (N_ref,) mini-batch matching score of each ref point: mean row sum of the plans over the
        valid subsets that sampled it (0 where never sampled). src_scores: (N_src,) likewise for columns.
      corr_scores: (C,) plan entry Gamma_aa of each sampled GT pair averaged over its occurrences (the
        mini-batch plan Gamma^{m,K} of Definition 1 restricted to the GT pairs; 0 where never sampled).
      objective: (K,) per-subset objective. marginal_error: (K,).
    """

    plans: jnp.ndarray
    ref_indices: jnp.ndarray
    src_indices: jnp.ndarray
    corr_indices: jnp.ndarray
    node_mask: jnp.ndarray
    subset_valid: jnp.ndarray
    targets: jnp.ndarray
    ref_scores: jnp.ndarray
    src_scores: jnp.ndarray
    corr_scores: jnp.ndarray
    objective: jnp.ndarray
    marginal_error: jnp.ndarray


def sample_subsets(key, corr_mask, num_subsets: int, subset_size: int):
    """Sample K subsets of m distinct valid correspondence rows, uniformly without replacement per subset.

    Args:
      key: PRNG key; corr_mask: (C,) bool. num_subsets K, subset_size m (static).
    Returns:
      (indices (K, m) int32 into the C rows, valid (K, m) bool). When fewer than m rows are valid, the
      remaining positions are filled with invalid rows (valid False); when C < m, with index 0.
    """
    c = corr_mask.shape[0]
    mask = corr_mask.astype(bool)
    if c < subset_size:  # static: pad so top_k has enough entries
        mask = jnp.concatenate([mask, jnp.zeros((subset_size - c,), bool)])
    keys = jax.random.split(key, num_subsets)

    def one(k):
        u = jax.random.uniform(k, mask.shape)
        score = jnp.where(mask, u, -1.0 - u)  # valid rows first, then padding in random order
        _, idx = jax.lax.top_k(score, subset_size)
        return idx.astype(jnp.int32), mask[idx]

    idx, valid = jax.vmap(one)(keys)
    return jnp.where(idx < c, idx, 0), valid


def _subset_problem(ref_feats, ref_points, src_feats, src_points, ri, si, nm, alpha):
    fr, pr = ref_feats[ri], ref_points[ri]
    fs, ps = src_feats[si], src_points[si]
    cp = costs.intra_affinity(fr, pr, alpha, None, nm)
    cq = costs.intra_affinity(fs, ps, alpha, None, nm)
    cpq = costs.inter_affinity(fr, fs, nm, nm)
    return FGMOProblem(cpq, cp, cq, nm, nm)


def fgmo_minibatch(key, ref: costs.Side, src: costs.Side, corr, corr_mask, config: FGMOConfig = _DEFAULT
                   ) -> FGMOMiniBatch:
    """Mini-batch FGMO (Definition 1): K subsets of m GT pairs, one batched solve (training entry point).

    jit/grad-safe: gradients flow to the features (and points) of both sides through the costs; subsets with
    fewer than m valid pairs are solved on their valid nodes only, subsets with fewer than ``config.min_pairs``
    are flagged invalid in ``subset_valid`` (their plans are all-zero, gradients finite).

    Args:
      key: PRNG key. ref: the reference's fine points, :class:`~gmonet_jax.solvers.costs.Side` (feats
        (N_ref, D), points (N_ref, 3); its overlap and mask are not used: the GT pairs say which nodes take part);
        src: the source's (N_src nodes).
      corr: (C, 2) int32 GT pairs (ref index, src index), padded; corr_mask: (C,) bool.
    Returns:
      FGMOMiniBatch (shapes in its docstring), K = config.num_subsets, m = config.subset_size.
    """
    ref_feats, ref_points, src_feats, src_points = ref.feats, ref.points, src.feats, src.points
    k, m = config.num_subsets, config.subset_size
    n_ref, n_src = ref_feats.shape[0], src_feats.shape[0]
    cidx, valid = sample_subsets(key, corr_mask, k, m)  # (K, m)
    pair = corr[jnp.clip(cidx, 0, corr.shape[0] - 1)]  # (K, m, 2)
    ri = jnp.clip(pair[..., 0], 0, n_ref - 1).astype(jnp.int32)
    si = jnp.clip(pair[..., 1], 0, n_src - 1).astype(jnp.int32)
    subset_valid = jnp.sum(valid, axis=1) >= config.min_pairs
    nm = valid & subset_valid[:, None]

    def one(args):
        ri_, si_, nm_ = args
        pr = _subset_problem(ref_feats, ref_points, src_feats, src_points, ri_, si_, nm_, config.alpha)
        return fgmo_solve(pr, config)

    method = resolve_batch_method(config.batch_method, in_jit=True)  # inside jit: no splitting across devices
    out = batch_map(one, method)((ri, si, nm))
    plans = out.plan  # (K, m, m)
    eye = jnp.eye(m, dtype=plans.dtype)
    targets = eye[None] * nm[:, :, None].astype(plans.dtype)
    nmf = nm.astype(plans.dtype)

    def scatter_mean(values, idx, size):
        tot = jax.ops.segment_sum((values * nmf).ravel(), idx.ravel(), num_segments=size)
        cnt = jax.ops.segment_sum(nmf.ravel(), idx.ravel(), num_segments=size)
        return jnp.where(cnt > 0, tot / jnp.maximum(cnt, 1.0), 0.0)

    diag = jnp.diagonal(plans, axis1=1, axis2=2)  # (K, m)
    return FGMOMiniBatch(
        plans=plans,
        ref_indices=ri,
        src_indices=si,
        corr_indices=cidx,
        node_mask=nm,
        subset_valid=subset_valid,
        targets=targets,
        ref_scores=scatter_mean(out.row_scores, ri, n_ref),
        src_scores=scatter_mean(out.col_scores, si, n_src),
        corr_scores=scatter_mean(diag, cidx, corr.shape[0]),
        objective=out.objective,
        marginal_error=out.marginal_error,
    )


def average_plan(batch: FGMOMiniBatch, n_ref: int, n_src: int, num_subsets_normalise: bool = True):
    """Dense mini-batch plan Gamma^{m,K,s} = 1/K sum_k Gamma_k scattered to (n_ref, n_src) (Definition 1).

    Dense (n_ref x n_src): for analysis on small clouds; training uses the sparse fields of FGMOMiniBatch.
    Only valid subsets are averaged (K = number of valid subsets when ``num_subsets_normalise``).
    """
    k, m, _ = batch.plans.shape
    w = batch.subset_valid.astype(batch.plans.dtype)
    vals = batch.plans * w[:, None, None]
    rows = jnp.broadcast_to(batch.ref_indices[:, :, None], (k, m, m)).ravel()
    cols = jnp.broadcast_to(batch.src_indices[:, None, :], (k, m, m)).ravel()
    dense = jnp.zeros((n_ref, n_src), vals.dtype).at[rows, cols].add(vals.ravel())
    denom = jnp.maximum(jnp.sum(w), 1.0) if num_subsets_normalise else k
    return dense / denom
