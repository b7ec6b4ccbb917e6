"""Small helpers shared by the solvers (log-domain scaling steps, masking, host-side validation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# A large finite negative log-value for masked kernel entries: exp() of it is exactly 0 in float32/64, sums of a
# few of them stay finite, and gradients through it are 0 (never NaN, unlike -inf - -inf).
NEG = -1e30


def safe_log(x: jnp.ndarray) -> jnp.ndarray:
    """log(x) with log(0) -> NEG (finite), NaN-free gradient at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), NEG)


def lse(x: jnp.ndarray, axis=None) -> jnp.ndarray:
    """logsumexp that stays finite (>= NEG) when every entry is NEG."""
    m = jax.lax.stop_gradient(jnp.max(x, axis=axis, keepdims=True))
    out = jnp.log(jnp.sum(jnp.exp(x - m), axis=axis, keepdims=True)) + m
    return jnp.squeeze(out, axis=axis) if axis is not None else out.reshape(())


def is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_shape(name: str, x, shape: tuple) -> None:
    """Raise ValueError if ``x.shape`` does not match ``shape`` (None entries are free)."""
    s = tuple(np.shape(x))
    if len(s) != len(shape) or any(e is not None and e != a for e, a in zip(shape, s, strict=True)):
        raise ValueError(f"argument {name!r} has shape {s}, expected {tuple('*' if e is None else e for e in shape)}")


def check_finite(name: str, x) -> None:
    if is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"argument {name!r} contains NaN or Inf")


def split_batch(fn, batch, num_chunks: int | None = None):
    """Host-level batching: fn on ``num_chunks`` (default: CPU count) contiguous chunks, concatenated.

    The chunk calls are dispatched asynchronously, so on a multi-core CPU they can run concurrently (one
    lax.map per core) - what a Python loop of jitted calls gets from async dispatch, with fewer dispatches.
    Not usable inside jit (the training step uses lax.map / vmap).
    """
    import os

    b = jax.tree.leaves(batch)[0].shape[0]
    k = max(1, min(num_chunks or os.cpu_count() or 1, b))
    bounds = np.linspace(0, b, k + 1).astype(int)
    outs = [fn(jax.tree.map(lambda a, i=i, j=j: a[i:j], batch)) for i, j in zip(bounds[:-1], bounds[1:], strict=True)]
    return jax.tree.map(lambda *a: jnp.concatenate(a), *outs)
