"""Interest-point sampling for the "N sampled points" protocol (paper Sec. IV-B; Predator).

Per cloud, N points are drawn without replacement with probability proportional to the point's score
(GMONet: matching score x overlap score); a cloud with fewer than N points is sampled with replacement, as in
the reference evaluation, so both clouds always give exactly N points. Sampling is seeded.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.registration.matching import _pad_rows


def sample_indices(scores: np.ndarray, num: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``num`` indices with probability proportional to ``scores``.

    Args:
      scores: (N,) non-negative finite scores (any scale; all-zero means uniform).
      num: how many points to keep (> 0).
      rng: numpy Generator (the seed of the protocol).
    Returns:
      (num,) int64 indices. Without replacement when N >= num; when fewer than ``num`` points have a positive
      score, all of those are kept and the rest is drawn uniformly from the zero-score points (a distribution
      with fewer non-zero entries than draws cannot be sampled without replacement).
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    n = len(s)
    if num <= 0:
        raise ValueError(f"number of samples must be positive, got {num}")
    if n == 0:
        raise ValueError("cannot sample from an empty cloud (0 points)")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores contain NaN or Inf")
    if np.any(s < 0):
        raise ValueError(f"scores must be non-negative (min {s.min():.3g})")
    total = s.sum()
    p = s / total if total > 0 else np.full(n, 1.0 / n)
    if n < num:
        return rng.choice(n, size=num, replace=True, p=p).astype(np.int64)
    positive = np.flatnonzero(p > 0)
    if len(positive) >= num:
        return rng.choice(n, size=num, replace=False, p=p).astype(np.int64)
    rest = np.flatnonzero(p == 0)
    extra = rng.choice(rest, size=num - len(positive), replace=False)
    return rng.permutation(np.concatenate([positive, extra])).astype(np.int64)


@partial(jax.jit, static_argnames=("chunk",))
def _max_cosine(a: jax.Array, b: jax.Array, num_b: jax.Array, chunk: int) -> jax.Array:
    """a (N, D) with N % chunk == 0, b (M, D) padded after ``num_b`` rows -> (N,) best cosine with a real b row."""
    a = a / jnp.maximum(jnp.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / jnp.maximum(jnp.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    valid = jnp.arange(b.shape[0]) < num_b  # (M,) padded rows never count

    def block(rows):  # (chunk, D) -> (chunk,)
        return jnp.max(jnp.where(valid[None, :], rows @ b.T, -jnp.inf), axis=1)

    return jax.lax.map(block, a.reshape(-1, chunk, a.shape[1])).reshape(-1)


def matching_scores(feats: np.ndarray, other_feats: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Per-point matching score: the largest normalised inner product with any feature of the other cloud,
    mapped from [-1, 1] to [0, 1] (the paper's "normalized inner-product matrix from point features").

    (N, D), (M, D) -> (N,) float32 in [0, 1]; memory ~ chunk x M floats.
    """

    a = np.asarray(feats, dtype=np.float32)
    b = np.asarray(other_feats, dtype=np.float32)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) == 0 or len(b) == 0:
        raise ValueError(f"features must be non-empty (N, D) and (M, D) with the same D, got {a.shape}, {b.shape}")
    chunk = int(min(chunk, max(8, -(-len(a) // 8) * 8)))
    best = _max_cosine(jnp.asarray(_pad_rows(a, chunk)), jnp.asarray(_pad_rows(b, 256)), jnp.int32(len(b)),
                       chunk=chunk)
    return np.asarray((best[: len(a)] + 1.0) * 0.5)


def interest_scores(overlap: np.ndarray, matching: np.ndarray) -> np.ndarray:
    """Sampling weight of a point: matching score x overlap score (paper Sec. IV-B)."""
    overlap = np.asarray(overlap, dtype=np.float64)
    matching = np.asarray(matching, dtype=np.float64)
    if overlap.shape != matching.shape:
        raise ValueError(f"overlap {overlap.shape} and matching {matching.shape} scores must have the same shape")
    return np.clip(overlap, 0.0, None) * np.clip(matching, 0.0, None)
