"""PGMO: partial fused Gromov-Wasserstein graph matching by an inexact proximal point method.

Paper Sec. III-D, Eq. (pgmp2) and Algorithm 1 (commented out in the .tex). The problem

    min_{Gamma in Pi(p, q, s)}  <C^PQ, Gamma> + w * sum_{ijkl} (C^P_ik - C^Q_jl)^2 Gamma_ij Gamma_kl,
    Pi(p, q, s) = {Gamma >= 0, Gamma 1 <= p, Gamma^T 1 <= q, 1^T Gamma 1 = s},

(w = ``gw_weight``; the paper's 1/2-scaled square loss is w = 0.5) is solved by K outer mirror-descent /
proximal steps (step 1/eps in the KL geometry, paper Eq. (convexot)),

    Gamma^{n+1} = Proj^KL_{Pi}( Gamma^n * exp(-grad(Gamma^n) / eps_n) ),

each followed by L log-domain Dykstra steps (rows -> columns -> mass) for the KL projection. What makes the
inexact (small L) scheme converge is that the *dual variables* of the projection (f, g, h: log row / column /
mass scalings, f, g <= 0) are carried from one outer step to the next (as IPOT carries its Sinkhorn scaling):
a fixed point then satisfies the KKT conditions of the unregularised partial FGW problem. A final exact
feasibility repair ("rounding", see :func:`core.round_to_polytope`) makes the plan satisfy Pi exactly. The choices
and the reasons are written in docs/interpretation.md ("Solvers").

Public API: :class:`PGMOProblem`, :class:`PGMOOutput`, :func:`pgmo_problem`, :func:`pgmo_solve` (jit-able
core), :func:`solve` / :func:`solve_batch` (the validating jitted front end, from :func:`core.make_front_end`),
:func:`pgmo_from_features` (the training step's entry point), :func:`pgmo_objective`, :func:`gw_tensor_product`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.config import PGMOConfig
from gmonet_jax.solvers import costs
from gmonet_jax.solvers._common import NEG, is_concrete, problem_checker, safe_log
from gmonet_jax.solvers.core import epsilon_schedule, log_scaling, make_front_end, round_to_polytope

_DEFAULT = PGMOConfig()

__all__ = [
    "PGMOProblem",
    "PGMOOutput",
    "pgmo_problem",
    "pgmo_solve",
    "solve",
    "solve_batch",
    "pgmo_from_features",
    "pgmo_objective",
    "gw_tensor_product",
]


class PGMOProblem(NamedTuple):
    """One partial FGW problem (a pytree; batch it by stacking leaves on a leading axis).

    Attributes:
      cost_pq: (N, M) inter-graph cost C^PQ.
      cost_p: (N, N) intra-graph affinity C^P (symmetric).
      cost_q: (M, M) intra-graph affinity C^Q (symmetric).
      p: (N,) row capacities (0 on padded rows).
      q: (M,) column capacities (0 on padded columns).
      mass: () total mass s to transport, 0 < s <= min(sum p, sum q).
    """

    cost_pq: jnp.ndarray
    cost_p: jnp.ndarray
    cost_q: jnp.ndarray
    p: jnp.ndarray
    q: jnp.ndarray
    mass: jnp.ndarray


class PGMOOutput(NamedTuple):
    """Result of :func:`pgmo_solve`.

    Attributes:
      plan: (N, M) transport plan Gamma in Pi(p, q, s) (zero on padded rows/columns).
      row_scores: (N,) matching scores Gamma 1 / p in [0, 1] (0 on padded rows) - the PGM loss target.
      col_scores: (M,) matching scores Gamma^T 1 / q in [0, 1].
      objective: () FGW objective of ``plan``.
      objectives: (num_outer,) objective of the iterate entering each outer step (for convergence plots).
      row_error: () max_i relative excess (Gamma 1 - p)_+ / p of the returned plan.
      col_error: () same for columns.
      mass_error: () |1^T Gamma 1 - s| / s of the returned plan.
      pre_round_error: () largest relative row/column excess before the final repair (how far the inexact
        iteration was from feasible; ~0 when it converged).
      num_iterations: () number of outer steps run.
    """

    plan: jnp.ndarray
    row_scores: jnp.ndarray
    col_scores: jnp.ndarray
    objective: jnp.ndarray
    objectives: jnp.ndarray
    row_error: jnp.ndarray
    col_error: jnp.ndarray
    mass_error: jnp.ndarray
    pre_round_error: jnp.ndarray
    num_iterations: jnp.ndarray


def pgmo_problem(
    cost_pq: jnp.ndarray,
    cost_p: jnp.ndarray,
    cost_q: jnp.ndarray,
    mass,
    p: jnp.ndarray | None = None,
    q: jnp.ndarray | None = None,
    row_mask: jnp.ndarray | None = None,
    col_mask: jnp.ndarray | None = None,
) -> PGMOProblem:
    """Build a :class:`PGMOProblem`; p, q default to uniform over the valid nodes (paper: uniform).

    Args:
      cost_pq: (N, M); cost_p: (N, N); cost_q: (M, M); mass: scalar s.
      p: optional (N,) capacities; q: optional (M,).
      row_mask: optional (N,) bool (False = padded); col_mask: optional (M,) bool. Masked nodes get capacity 0.
    """
    n, m = cost_pq.shape
    rm = jnp.ones((n,), bool) if row_mask is None else jnp.asarray(row_mask, bool)
    cm = jnp.ones((m,), bool) if col_mask is None else jnp.asarray(col_mask, bool)
    dt = cost_pq.dtype
    if p is None:
        p = rm.astype(dt) / jnp.maximum(jnp.sum(rm), 1)
    if q is None:
        q = cm.astype(dt) / jnp.maximum(jnp.sum(cm), 1)
    p = jnp.where(rm, p, 0.0).astype(dt)
    q = jnp.where(cm, q, 0.0).astype(dt)
    return PGMOProblem(cost_pq, cost_p, cost_q, p, q, jnp.asarray(mass, dt))


def gw_tensor_product(cost_p, cost_q, plan):
    """L(C^P, C^Q, Gamma)_ij = sum_kl (C^P_ik - C^Q_jl)^2 Gamma_kl (Peyre et al. 2016, Prop. 1).

    Uses the plan's actual marginals (r = Gamma 1, c = Gamma^T 1), not p and q, so it is exact for a partial
    plan. Args: cost_p (N, N), cost_q (M, M), plan (N, M). Returns (N, M).
    """
    r = jnp.sum(plan, axis=1)
    c = jnp.sum(plan, axis=0)
    const = (cost_p * cost_p) @ r  # (N,)
    const_q = (cost_q * cost_q) @ c  # (M,)
    return const[:, None] + const_q[None, :] - 2.0 * (cost_p @ plan @ cost_q.T)


def pgmo_objective(plan, problem: PGMOProblem, gw_weight: float = 0.5):
    """<C^PQ, Gamma> + w sum_ijkl (C^P_ik - C^Q_jl)^2 Gamma_ij Gamma_kl (Eq. (pgmp2); w = 0.5 in the paper)."""
    tens = gw_tensor_product(problem.cost_p, problem.cost_q, plan)
    return jnp.sum((problem.cost_pq + gw_weight * tens) * plan)


def _clamp_mass(problem: PGMOProblem, config: PGMOConfig):
    cap = jnp.minimum(jnp.sum(problem.p), jnp.sum(problem.q))
    return jnp.clip(problem.mass, config.min_mass * cap, cap)


def pgmo_solve(problem: PGMOProblem, config: PGMOConfig = _DEFAULT) -> PGMOOutput:
    """Solve one partial FGW problem (jit-able core; no validation, see :func:`solve`).

    Traced masses are clamped to [min_mass * cap, cap], cap = min(sum p, sum q) (documented clamp, so a
    training pair with s = 0 gives a tiny plan instead of NaN). Differentiable end to end (unrolled).
    """
    cpq, cp, cq, p, q = problem.cost_pq, problem.cost_p, problem.cost_q, problem.p, problem.q
    dt = cpq.dtype
    m = cpq.shape[1]
    row_valid, col_valid = p > 0, q > 0
    valid = row_valid[:, None] & col_valid[None, :]
    s = _clamp_mass(problem, config)
    log_p, log_q, log_s = safe_log(p), safe_log(q), jnp.log(s)
    w = config.gw_weight

    # Gamma^0 = p q^T rescaled to mass s (Algorithm 1 starts from p q^T; rescaling keeps it in Pi).
    plan0 = p[:, None] * q[None, :] * (s / jnp.maximum(jnp.sum(p) * jnp.sum(q), 1e-30))
    log_plan0 = jnp.where(valid, safe_log(plan0), NEG)
    eps_sched = epsilon_schedule(config.epsilon, config.epsilon_start, config.num_outer, dt)

    def outer(carry, eps):
        log_plan, g, h = carry
        plan = jnp.exp(log_plan)
        tens = gw_tensor_product(cp, cq, plan)
        obj = jnp.sum((cpq + w * tens) * plan)
        grad = cpq + 2.0 * w * tens  # d objective / d Gamma
        logk = jnp.where(valid, log_plan - grad / eps, NEG)
        if not config.warm_start:
            g, h = jnp.zeros_like(g), jnp.zeros_like(h)
        # L Dykstra cycles rows -> columns -> mass for the KL projection onto Pi(p, q, s); f, g <= 0 are the
        # log multipliers of Gamma 1 <= p, Gamma^T 1 <= q, h the mass scaling.
        f, g, h = log_scaling(logk, config.num_inner, g, h, log_p=log_p, log_q=log_q, row_valid=row_valid,
                              col_valid=col_valid, cap=0.0, log_mass=log_s)
        log_plan = jnp.where(valid, logk + f[:, None] + g[None, :] + h, NEG)
        return (log_plan, g, h), obj

    init = (log_plan0, jnp.zeros((m,), dt), jnp.zeros((), dt))
    (log_plan, _, _), objectives = jax.lax.scan(outer, init, eps_sched)
    plan = jnp.where(valid, jnp.exp(log_plan), 0.0)

    def rel_excess(x, cap, ok):
        return jnp.max(jnp.where(ok, jnp.maximum(x - cap, 0.0) / jnp.where(ok, cap, 1.0), 0.0))

    pre = jnp.maximum(rel_excess(plan.sum(1), p, row_valid), rel_excess(plan.sum(0), q, col_valid))
    if config.final_rounding:
        plan = round_to_polytope(plan, p, q, s)
    r, c = plan.sum(1), plan.sum(0)
    row_scores = jnp.clip(jnp.where(row_valid, r / jnp.where(row_valid, p, 1.0), 0.0), 0.0, 1.0)
    col_scores = jnp.clip(jnp.where(col_valid, c / jnp.where(col_valid, q, 1.0), 0.0), 0.0, 1.0)
    return PGMOOutput(
        plan=plan,
        row_scores=row_scores,
        col_scores=col_scores,
        objective=pgmo_objective(plan, problem, w),
        objectives=objectives,
        row_error=rel_excess(r, p, row_valid),
        col_error=rel_excess(c, q, col_valid),
        mass_error=jnp.abs(jnp.sum(plan) - s) / s,
        pre_round_error=pre,
        num_iterations=jnp.asarray(config.num_outer, jnp.int32),
    )


_check_fields = problem_checker({"p": "n", "q": "m", "mass": ""}, finite=PGMOProblem._fields)


def _validate(problem: PGMOProblem, batched: bool) -> None:
    _check_fields(problem, batched)
    if all(is_concrete(getattr(problem, k)) for k in ("p", "q", "mass")):
        p, q, s = np.asarray(problem.p), np.asarray(problem.q), np.asarray(problem.mass)
        if np.any(p < 0) or np.any(q < 0):
            raise ValueError("arguments 'p' and 'q' must be non-negative")
        cap = np.minimum(p.sum(-1), q.sum(-1))
        if np.any(s <= 0):
            raise ValueError(f"argument 'mass' must be > 0, got {s}")
        if np.any(s > cap * (1 + 1e-5)):
            raise ValueError(f"argument 'mass' ({s}) exceeds min(sum p, sum q) = {cap}")


_front = make_front_end(pgmo_solve, _validate, PGMOConfig)
solve, solve_batch = _front.solve, _front.solve_batch


def pgmo_from_features(ref: costs.Side, src: costs.Side, mass, config: PGMOConfig = _DEFAULT) -> PGMOOutput:
    """PGMO on padded superpoints (the training step's call; jit/grad-safe, no host checks).

    Builds C^P, C^Q (with the overlap-weighted geometric term, alpha = config.alpha), C^PQ and uniform
    marginals over the valid superpoints, then :func:`pgmo_solve`. ``mass`` is s as a fraction of the
    (unit) total mass, e.g. the fraction of superpoints with a GT patch partner; it may be traced.

    Args:
      ref: the reference superpoints, :class:`~gmonet_jax.solvers.costs.Side` of N nodes (feats (N, D), points
        (N, 3), overlap (N,) in [0, 1], mask (N,) bool); src: the source's, M nodes.
      mass: () scalar s in (0, 1].
    Returns:
      PGMOOutput with plan (N, M), row_scores (N,), col_scores (M,) in [0, 1].
    """
    cp = costs.intra_affinity(ref.feats, ref.points, config.alpha, ref.overlap, ref.mask)
    cq = costs.intra_affinity(src.feats, src.points, config.alpha, src.overlap, src.mask)
    cpq = costs.inter_affinity(ref.feats, src.feats, ref.mask, src.mask)
    problem = pgmo_problem(cpq, cp, cq, mass, row_mask=ref.mask, col_mask=src.mask)
    return pgmo_solve(problem, config)
