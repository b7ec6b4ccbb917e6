"""Intra- and inter-graph affinity (cost) matrices of the graph-matching optimizers.

Paper Sec. III-D (PGMO, superpoints) and Sec. III-F (FGMO, fine points):

* ``C^P_ij  = ||f_i - f_j|| + o_i o_j alpha ||p_i - p_j||``   (intra, PGMO; FGMO drops the overlap factor)
* ``C^PQ_ij = ||f^P_i - f^Q_j||``                               (inter)

All functions are pure, jit/vmap/grad-safe, work on one (unbatched) graph pair and take boolean masks for padded
nodes: every entry that touches a padded node is exactly 0 (the solvers also give such nodes zero mass). The
Euclidean norm uses a guarded square root so the gradient on the diagonal (distance 0) is 0, not NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Side", "pairwise_distance", "intra_affinity", "inter_affinity"]


class Side(NamedTuple):
    """One graph of a matching problem - the nodes of one cloud: features (N, D), positions (N, 3), overlap scores
    (N,) in [0, 1] (None: all 1) and the validity mask (N,) bool of padded nodes (None: all valid)."""

    feats: jax.Array
    points: jax.Array
    overlap: jax.Array | None = None
    mask: jax.Array | None = None

_SQ_EPS = 1e-12  # below this squared distance the norm (and its gradient) is taken as 0


def pairwise_distance(x: jnp.ndarray, y: jnp.ndarray) -> jnp.ndarray:
    """Euclidean distances ``||x_i - y_j||``.

    Args:
      x: (N, D); y: (M, D).
    Returns:
      (N, M). Computed from explicit differences (exact to float rounding, unlike the ``|x|^2 + |y|^2 - 2xy``
      expansion) with a NaN-free gradient at coincident points.
    """
    diff = x[:, None, :] - y[None, :, :]  # (N, M, D)
    sq = jnp.sum(diff * diff, axis=-1)  # (N, M)
    ok = sq > _SQ_EPS
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _pair_mask(mask_a: jnp.ndarray | None, mask_b: jnp.ndarray | None, n: int, m: int) -> jnp.ndarray:
    a = jnp.ones((n,), bool) if mask_a is None else mask_a.astype(bool)
    b = jnp.ones((m,), bool) if mask_b is None else mask_b.astype(bool)
    return a[:, None] & b[None, :]


def intra_affinity(
    feats: jnp.ndarray,
    points: jnp.ndarray,
    alpha: float | jnp.ndarray,
    overlap: jnp.ndarray | None = None,
    mask: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Intra-graph affinity ``C_ij = ||f_i - f_j|| + o_i o_j alpha ||x_i - x_j||`` (paper Sec. III-D / III-F).

    Args:
      feats: (N, D) node features.
      points: (N, 3) node coordinates.
      alpha: weight of the geometric term (paper: 0.01).
      overlap: optional (N,) overlap scores o_i in [0, 1]; None gives the FGMO form (factor 1).
      mask: optional (N,) bool, False for padded nodes.
    Returns:
      (N, N) symmetric, zero diagonal, zero on rows/columns of padded nodes.
    """
    n = feats.shape[0]
    geo = pairwise_distance(points, points)
    if overlap is not None:
        geo = overlap[:, None] * overlap[None, :] * geo
    c = pairwise_distance(feats, feats) + alpha * geo
    return jnp.where(_pair_mask(mask, mask, n, n), c, 0.0)


def inter_affinity(
    feats_p: jnp.ndarray,
    feats_q: jnp.ndarray,
    mask_p: jnp.ndarray | None = None,
    mask_q: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Inter-graph affinity (linear cost) ``C^PQ_ij = ||f^P_i - f^Q_j||`` (paper Sec. III-D / III-F).

    Args:
      feats_p: (N, D); feats_q: (M, D); mask_p: optional (N,) bool; mask_q: optional (M,) bool.
    Returns:
      (N, M), zero where either node is padded.
    """
    c = pairwise_distance(feats_p, feats_q)
    return jnp.where(_pair_mask(mask_p, mask_q, feats_p.shape[0], feats_q.shape[0]), c, 0.0)
