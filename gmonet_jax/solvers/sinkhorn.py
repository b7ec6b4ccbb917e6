"""Log-domain entropic OT on the linear cost C^PQ alone (the no-graph baseline of the solver experiments)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from gmonet_jax.solvers._common import NEG, safe_log
from gmonet_jax.solvers.core import log_scaling

__all__ = ["SinkhornOutput", "sinkhorn"]


class SinkhornOutput(NamedTuple):
    """plan: (N, M); marginal_error: () max |Gamma 1 - p| (columns are exact after the last step)."""

    plan: jnp.ndarray
    marginal_error: jnp.ndarray


def sinkhorn(cost, p=None, q=None, epsilon: float = 0.01, num_iters: int = 200) -> SinkhornOutput:
    """argmin <C, Gamma> - epsilon H(Gamma) s.t. Gamma 1 = p, Gamma^T 1 = q (log-domain Sinkhorn, lax loop).

    Args: cost (N, M); p (N,), q (M,) default uniform (zero entries = padded nodes); epsilon, num_iters static.
    """
    n, m = cost.shape
    p = jnp.full((n,), 1.0 / n, cost.dtype) if p is None else p
    q = jnp.full((m,), 1.0 / m, cost.dtype) if q is None else q
    log_p, log_q = safe_log(p), safe_log(q)
    valid = (p > 0)[:, None] & (q > 0)[None, :]
    logk = jnp.where(valid, -cost / epsilon, NEG)

    f, g, _ = log_scaling(logk, num_iters, log_p=log_p, log_q=log_q, row_valid=p > 0, col_valid=q > 0)
    plan = jnp.where(valid, jnp.exp(logk + f[:, None] + g[None, :]), 0.0)
    return SinkhornOutput(plan, jnp.max(jnp.abs(plan.sum(1) - p)))
