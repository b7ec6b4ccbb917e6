"""The skeleton the solvers share (after ott-jax: one scaling loop, one epsilon schedule, one front end).

* :func:`log_scaling` - the fixed-point loop of log-domain scaling of dual potentials (Sinkhorn; Dykstra for
  capped marginals and a total-mass constraint), used by PGMO, FGMO, Sinkhorn and ``lgr.log_optimal_transport``.
* :func:`epsilon_schedule` - the geometric continuation of the entropic / proximal weight over the outer steps.
* :func:`scale_down` and :func:`round_to_polytope` - feasibility repair of a final plan.
* :func:`batch_map` and :func:`make_front_end` - from a single-problem solve to the validated, jitted ``solve`` /
  ``solve_batch`` of each solver module.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from gmonet_jax.solvers._common import NEG, inner_batch_method, lse, resolve_batch_method, split_batch

__all__ = [
    "log_scaling",
    "epsilon_schedule",
    "scale_down",
    "round_to_polytope",
    "batch_map",
    "FrontEnd",
    "make_front_end",
]


def _scaling_half_step(logk, dual, log_marginal, axis: int, valid, cap, shift):
    """The dual along ``axis`` (-1: rows, -2: columns) that scales exp(logk + other dual + shift) to its marginal.

    Returns (new dual, log sums of the kernel + shift along ``axis``).
    """
    other = dual[..., None, :] if axis == -1 else dual[..., :, None]
    log_sums = lse(logk + other, axis=axis)
    if shift is not None:
        log_sums = log_sums + shift
    new = -log_sums if log_marginal is None else log_marginal - log_sums
    if cap is not None:
        new = jnp.minimum(new, cap)
    return (new if valid is None else jnp.where(valid, new, 0.0)), log_sums


def log_scaling(
    logk: jnp.ndarray,
    num_iters: int,
    g: jnp.ndarray | None = None,
    h: jnp.ndarray | None = None,
    *,
    log_p: jnp.ndarray | None = None,
    log_q: jnp.ndarray | None = None,
    row_valid: jnp.ndarray | None = None,
    col_valid: jnp.ndarray | None = None,
    cap=None,
    log_mass: jnp.ndarray | None = None,
):
    """``num_iters`` log-domain scaling cycles rows -> columns (-> total mass) on one kernel, in one fori_loop.

    Each cycle sets f_i = min(log p_i - log sum_j exp(logk_ij + g_j + h), cap), then g from the new f likewise;
    with ``log_mass`` a third step h += log s - log 1^T Gamma 1 scales the total to s. cap None (or +inf) is
    Sinkhorn (Gamma 1 = p, Gamma^T 1 = q); cap 0 the Dykstra / KL projection onto Gamma 1 <= p, Gamma^T 1 <= q
    (f, g are then the log multipliers of the inequalities). Duals start from ``g`` and ``h`` (warm start;
    default 0) and f = 0, and they are 0 outside ``row_valid`` / ``col_valid``.

    Args:
      logk: (..., N, M) log kernel, NEG on masked entries (leading axes are batch axes).
      num_iters: number of cycles.
      g: optional (..., M) initial column duals; h: optional () initial mass dual (the shift of every sum).
      log_p: (..., N), log_q: (..., M) log marginals; None means marginal 1 (log 0).
      row_valid: optional (N,) bool; col_valid: optional (M,) bool.
      cap: optional upper bound of f and g (scalar).
      log_mass: optional () log s: adds the mass step (PGMO's partial polytope).
    Returns:
      (f (..., N), g (..., M), h () or None); the scaled plan is exp(logk + f[:, None] + g[None, :] + h).
    """
    f = jnp.zeros(logk.shape[:-1], logk.dtype)
    g = jnp.zeros(logk.shape[:-2] + logk.shape[-1:], logk.dtype) if g is None else g
    if log_mass is not None and h is None:
        h = jnp.zeros((), logk.dtype)

    def cycle(_, duals):
        _, g, h = duals
        f, _ = _scaling_half_step(logk, g, log_p, -1, row_valid, cap, h)
        g, col_lse = _scaling_half_step(logk, f, log_q, -2, col_valid, cap, h)
        if log_mass is not None:
            total = col_lse + g  # (..., M) log column sums after the column step
            total = lse(total if col_valid is None else jnp.where(col_valid, total, NEG))
            h = h + log_mass - total
        return f, g, h

    return jax.lax.fori_loop(0, num_iters, cycle, (f, g, h))


def epsilon_schedule(epsilon: float, epsilon_start: float | None, num_steps: int, dtype) -> jnp.ndarray:
    """(num_steps,) weights decreasing geometrically from ``epsilon_start`` to ``epsilon`` (constant when None)."""
    if epsilon_start is None or num_steps == 1:
        return jnp.full((num_steps,), epsilon, dtype)
    t = jnp.arange(num_steps, dtype=dtype) / (num_steps - 1)
    return (epsilon_start * (epsilon / epsilon_start) ** t).astype(dtype)


def _shrink(total, cap):
    """Factor min(1, cap / total): brings ``total`` down to ``cap`` where it exceeds it.

    The denominator is guarded by the selecting condition itself: a total of ~1e-40 would otherwise give
    cap / total**2 = inf in the unselected branch's gradient, and inf * 0 = NaN.
    """
    over = total > cap
    return jnp.where(over, cap / jnp.where(over, total, 1.0), 1.0)


def scale_down(plan: jnp.ndarray, p, q) -> jnp.ndarray:
    """Rows of ``plan`` (N, M) scaled down to sums <= p (N,) or scalar, then columns to <= q (M,) or scalar."""
    plan = plan * _shrink(jnp.sum(plan, axis=1), p)[:, None]
    return plan * _shrink(jnp.sum(plan, axis=0), q)[None, :]


def round_to_polytope(plan, p, q, mass):
    """Exact feasibility repair onto Pi(p, q, s) (differentiable; an Altschuler-style rounding for partial OT).

    Rows are scaled down to <= p, then columns to <= q (then all entries, if the mass still exceeds s). The
    missing mass d = s - 1^T Gamma 1 >= 0 is added as the rank-one term
    ``d * (p - Gamma 1)(q - Gamma^T 1)^T / (|p - Gamma 1|_1 |q - Gamma^T 1|_1)``, which fits in the slack because
    d <= |p - Gamma 1|_1 when s <= sum p (likewise for q). Result: Gamma >= 0, Gamma 1 <= p, Gamma^T 1 <= q,
    1^T Gamma 1 = s up to float rounding. The correction is small when the iteration converged.
    Args: plan (N, M), p (N,), q (M,), mass (). Returns (N, M).
    """
    plan = scale_down(plan, p, q)
    plan = plan * _shrink(jnp.sum(plan), mass)  # excess mass (float error)
    sr = jnp.maximum(p - jnp.sum(plan, axis=1), 0.0)
    sc = jnp.maximum(q - jnp.sum(plan, axis=0), 0.0)
    deficit = jnp.maximum(mass - jnp.sum(plan), 0.0)
    denom = jnp.sum(sr) * jnp.sum(sc)
    scale = jnp.where(denom > 1e-30, deficit / jnp.where(denom > 1e-30, denom, 1.0), 0.0)
    return plan + scale * sr[:, None] * sc[None, :]


def batch_map(fn: Callable, method: str) -> Callable:
    """``fn`` of one problem -> ``fn`` of problems stacked on a leading axis, by "vmap" or "map" (lax.map)."""
    if method == "vmap":
        return jax.vmap(fn)
    if method == "map":
        return lambda xs: jax.lax.map(fn, xs)
    raise ValueError(f"argument 'method' must be 'vmap' or 'map' inside the batched solver, got {method!r}")


class FrontEnd(NamedTuple):
    """What :func:`make_front_end` builds for one solver.

    Attributes:
      solve: ``solve(problem, config)``, validated, then the jitted single solve.
      solve_batch: ``solve_batch(problems, config, method=None)``, validated, then one batched call.
      solve_jit: the jitted single solve without validation (config static); the per-problem call of "split".
      batch_jit: the jitted batched solve ``(problems, config, method)`` (config and method static).
    """

    solve: Callable
    solve_batch: Callable
    solve_jit: Callable
    batch_jit: Callable


def make_front_end(solve_one: Callable, validate: Callable, config_type: type) -> FrontEnd:
    """The validated, jitted entry points of a solver, from its single-problem core.

    Args:
      solve_one: ``solve_one(problem, config) -> output``, jit/vmap-able, for one unbatched problem.
      validate: ``validate(problem, batched: bool)``, host-side checks that raise ValueError naming the argument;
        it runs before anything is traced, so bad input never reaches jit.
      config_type: the solver's frozen config dataclass (hashable: it is a static jit argument); its default
        instance is the default config, and any other type raises TypeError.
    Returns:
      :class:`FrontEnd`; the solver module publishes its ``solve`` and ``solve_batch``.
    """
    default = config_type()
    core = solve_one.__name__
    solve_jit = jax.jit(solve_one, static_argnames=("config",))

    def batch_impl(problems, config, method):
        return batch_map(lambda pr: solve_one(pr, config), method)(problems)

    batch_jit = jax.jit(batch_impl, static_argnames=("config", "method"))

    def check_config(config):
        if not isinstance(config, config_type):
            raise TypeError(f"argument 'config' must be a {config_type.__name__}, got {type(config).__name__}")

    def solve(problem, config=default):
        check_config(config)
        validate(problem, batched=False)
        return solve_jit(problem, config)

    def solve_batch(problems, config=default, method: str | None = None):
        check_config(config)
        validate(problems, batched=True)
        method = resolve_batch_method(method or config.batch_method)
        if method == "split":
            return split_batch(batch_jit, problems, config, inner_batch_method(), single=solve_jit)
        return batch_jit(problems, config, method)

    solve.__doc__ = (f"Validated, jitted :func:`{core}` for one problem (raises ValueError on bad shapes / values, "
                     f"TypeError for a config that is not a {config_type.__name__}).")
    solve_batch.__doc__ = f"""B stacked problems (leaves with a leading axis B) by :func:`{core}` in one compiled call.

    ``method``: "vmap", "map" (one lax.map), "split" (the batch split across the local devices, each solving
    its chunk with lax.map on CPU or vmap on accelerators; see _common.split_batch) or "auto"/None
    (config.batch_method; auto = split when there are several local devices, else lax.map on CPU and vmap on
    accelerators). On a multi-core CPU, "split" needs several host devices: call :func:`use_cpu_cores` right
    after ``import jax``. Validation as in ``solve``.
    """
    for fn in (solve, solve_batch):
        fn.__module__ = solve_one.__module__
        fn.__qualname__ = fn.__name__
    return FrontEnd(solve, solve_batch, solve_jit, batch_jit)
