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


@partial(jax.jit, static_argnames=("chunk",))
def _nn_kernel(query: jax.Array, support: jax.Array, num_support: jax.Array, chunk: int):
    """query (Q, D) with Q % chunk == 0, support (S, D) -> (idx (Q,) int32, squared distance (Q,))."""
    s_norm = jnp.sum(support * support, axis=1)  # (S,)
    valid = jnp.arange(support.shape[0]) < num_support  # (S,) shadow rows are invalid
    blocks = query.reshape(-1, chunk, query.shape[1])  # (Q/chunk, chunk, D)

    def one_block(q):  # q: (chunk, D)
        d2 = jnp.sum(q * q, axis=1)[:, None] - 2.0 * q @ support.T + s_norm[None, :]  # (chunk, S)
        d2 = jnp.where(valid[None, :], d2, jnp.inf)
        idx = jnp.argmin(d2, axis=1).astype(jnp.int32)
        return idx, jnp.maximum(jnp.take_along_axis(d2, idx[:, None], axis=1)[:, 0], 0.0)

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
