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
