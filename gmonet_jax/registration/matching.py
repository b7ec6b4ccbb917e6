"""Feature-space nearest neighbours in JAX (the correspondences RANSAC sees).

Distances are computed chunk by chunk with ``lax.map`` so a 5000 x 5000 problem with 256-d features needs
only ``chunk x M`` floats at a time. Both clouds are padded on the host to a multiple of ``chunk`` so the jitted
kernel compiles once per (padded size, feature dim); padded reference rows get distance ``+inf`` and can never
be chosen (validity comes from the index, never from the padded values).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


def _pad_rows(x: np.ndarray, multiple: int) -> np.ndarray:
    n = x.shape[0]
    target = max(multiple, -(-n // multiple) * multiple)
    if target == n:
        return x
    return np.concatenate([x, np.zeros((target - n, x.shape[1]), dtype=x.dtype)], axis=0)


def first_argmax(x: jax.Array, axis: int) -> jax.Array:
    """``jnp.argmax(x, axis)`` (int32; the first index among equal maxima, as argmax) as two plain reductions: the
    maximum, then the smallest index holding it (a float max of negated indices). XLA's CPU backend runs argmax as
    a scalar loop over (value, index) pairs, several times slower than these vectorised passes
    (docs/benchmarks-history.md).

    ``x`` must be finite and a materialised array - a matrix product's output, say - not an elementwise
    expression: XLA may fuse such an expression into both reductions and evaluate it twice with different rounding
    (one with fused multiply-adds), and the second pass would then miss the maximum (a miss gives the last index).
    The callers here pass similarity matrices that are matrix products; their tests compare with ``jnp.argmax``."""
    size = x.shape[axis]
    top = jnp.max(x, axis=axis, keepdims=True)
    iota = jax.lax.broadcasted_iota(jnp.float32, x.shape, axis % x.ndim)  # indices < 2^24 are exact in float32
    first = -jnp.max(jnp.where(x == top, -iota, -jnp.float32(size)), axis=axis)
    return jnp.minimum(first, size - 1).astype(jnp.int32)


@partial(jax.jit, static_argnames=("chunk",))
def _nn_kernel(query: jax.Array, support: jax.Array, num_support: jax.Array, chunk: int):
    """query (Q, D) with Q % chunk == 0, support (S, D) -> (idx (Q,) int32, squared distance (Q,))."""
    # |q - s|^2 = |q|^2 - 2 (q.s - |s|^2 / 2): the nearest support row maximises q.s - |s|^2 / 2, one matrix
    # product of [q, 1] with [s, -|s|^2 / 2] (-inf for shadow rows), whose output both reductions of
    # first_argmax read
    valid = jnp.arange(support.shape[0]) < num_support  # (S,) shadow rows are invalid
    bias = jnp.where(valid, -0.5 * jnp.sum(support * support, axis=1), -jnp.inf)
    aug_support = jnp.concatenate([support, bias[:, None]], axis=1)  # (S, D + 1)
    blocks = query.reshape(-1, chunk, query.shape[1])  # (Q/chunk, chunk, D)

    def one_block(q):  # q: (chunk, D)
        score = jnp.concatenate([q, jnp.ones((chunk, 1), q.dtype)], axis=1) @ aug_support.T  # (chunk, S)
        idx = first_argmax(score, axis=1)
        return idx, jnp.sum(jnp.square(q - support[idx]), axis=1)

    idx, dist = jax.lax.map(one_block, blocks)
    return idx.reshape(-1), dist.reshape(-1)


def nearest_neighbors(query: np.ndarray, support: np.ndarray, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """For every query feature its nearest support feature (Euclidean).

    Args:
      query: (Q, D) features.
      support: (S, D) features, S >= 1.
      chunk: query rows per block (memory ~ chunk * S floats).
    Returns:
      idx (Q,) int64 into ``support`` and the Euclidean feature distance (Q,) float32.
    """
    query = np.asarray(query, dtype=np.float32)
    support = np.asarray(support, dtype=np.float32)
    if query.ndim != 2 or support.ndim != 2 or query.shape[1] != support.shape[1]:
        raise ValueError(f"features must be (N, D) and (M, D) with the same D, got {query.shape} and {support.shape}")
    if len(support) == 0 or len(query) == 0:
        raise ValueError(f"cannot match empty feature sets (query {query.shape}, support {support.shape})")
    for name, f in (("query", query), ("support", support)):
        if not np.all(np.isfinite(f)):
            raise ValueError(f"{name} features contain NaN or Inf")
    chunk = int(min(chunk, max(8, -(-len(query) // 8) * 8)))
    q = _pad_rows(query, chunk)
    s = _pad_rows(support, 256)
    idx, d2 = _nn_kernel(jnp.asarray(q), jnp.asarray(s), jnp.int32(len(support)), chunk=chunk)
    idx = np.asarray(idx)[: len(query)].astype(np.int64)
    return idx, np.sqrt(np.asarray(d2)[: len(query)])


def feature_correspondences(
    src_feats: np.ndarray, ref_feats: np.ndarray, mutual: bool = False, chunk: int = 1024
) -> np.ndarray:
    """Correspondences (src index, ref index): each src point's nearest ref feature, optionally kept only when
    the src point is also the ref point's nearest src feature (mutual nearest neighbours).

    Returns an (K, 2) int64 array; K == len(src_feats) when ``mutual`` is False.
    """
    src_to_ref, _ = nearest_neighbors(src_feats, ref_feats, chunk)
    src_idx = np.arange(len(src_to_ref))
    if mutual:
        ref_to_src, _ = nearest_neighbors(ref_feats, src_feats, chunk)
        keep = ref_to_src[src_to_ref] == src_idx
        src_idx, src_to_ref = src_idx[keep], src_to_ref[keep]
    return np.stack([src_idx, src_to_ref], axis=1).astype(np.int64)
