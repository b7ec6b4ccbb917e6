"""Synthetic graph-matching problems with known answers (numpy, host side), for experiments and benchmarks.

:func:`make_pfgw_problem` follows the recipe of ``shared/data/solvers/README.md``: a point set X with unit
features FX, and Y a noisy permuted copy of X in which a fraction of the points are replaced by outliers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["make_pfgw_problem", "make_symmetric_problem", "noisy_pair", "recovered_fraction"]


def _cdist(a, b):
    return np.sqrt(np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 0.0))


def make_pfgw_problem(n=256, outlier_frac=0.3, feat_noise=0.6, pos_noise=0.02, dim=32, alpha=0.5, seed=0,
                      geometry_only_intra=False):
    """One partial FGW problem (keys as in the shared npz files: C1, C2, CPQ, p, q, s, match_of_col, X, Y, FX, FY).

    Args:
      n: points per set (N = M = n). outlier_frac: fraction R of Y replaced by outliers (s = 1 - R).
      feat_noise: feature noise (times 1/sqrt(dim), before re-normalising). pos_noise: position noise.
      alpha: weight of the geometric term in C1, C2.
      geometry_only_intra: intra costs from positions only (alpha ||x_i - x_j||), so the graph term carries
        information independent of the (noisy) features.
    Returns:
      dict of float32 arrays; ``match_of_col[j]`` is the row matched to column j or -1 (outlier).
    """
    rng = np.random.default_rng(seed)
    x, fx, y, fy, rows = noisy_pair(rng, n, n, outlier_frac, feat_noise, pos_noise, dim)
    return _problem(rng, x, fx, y, fy, rows, alpha, geometry_only_intra)


def noisy_pair(rng: np.random.Generator, n: int, m: int, outlier_frac: float, feat_noise: float,
               pos_noise: float, dim: int):
    """A point set with unit features and a noisy partial copy, not yet permuted.

    Returns X (n, 3), FX (n, dim), Y (m, 3), FY (m, dim) unit rows, and ``rows`` (m_in,): Y's first m_in =
    round(m (1 - outlier_frac)) points are noisy copies of X[rows], the rest outliers (N(0, 1.5^2) positions,
    random features)."""
    x = rng.normal(size=(n, 3))
    fx = rng.normal(size=(n, dim))
    fx /= np.linalg.norm(fx, axis=1, keepdims=True)
    n_in = int(round(m * (1 - outlier_frac)))
    rows = rng.permutation(n)[:n_in]
    y = np.concatenate([x[rows] + pos_noise * rng.normal(size=(n_in, 3)), 1.5 * rng.normal(size=(m - n_in, 3))])
    fy = np.concatenate([fx[rows] + feat_noise / np.sqrt(dim) * rng.normal(size=(n_in, dim)),
                         rng.normal(size=(m - n_in, dim))])
    fy /= np.linalg.norm(fy, axis=1, keepdims=True)
    return x, fx, y, fy, rows


def _problem(rng, x, fx, y, fy, rows, alpha, geometry_only_intra=False) -> dict:
    """Permute Y (its first len(rows) points are the inliers of ``rows``), build the normalised costs."""
    n, n_in = len(y), len(rows)
    match = np.concatenate([rows, -np.ones(n - n_in, np.int64)])
    perm = rng.permutation(n)
    y, fy, match = y[perm], fy[perm], match[perm]
    if geometry_only_intra:
        c1, c2 = alpha * _cdist(x, x), alpha * _cdist(y, y)
    else:
        c1 = _cdist(fx, fx) + alpha * _cdist(x, x)
        c2 = _cdist(fy, fy) + alpha * _cdist(y, y)
    scale = max(c1.max(), c2.max())
    cpq = _cdist(fx, fy)
    f32 = lambda a: np.asarray(a, np.float32)
    return {
        "C1": f32(c1 / scale), "C2": f32(c2 / scale), "CPQ": f32(cpq / max(cpq.max(), 1e-12)),
        "p": np.full(len(x), 1.0 / len(x), np.float32), "q": np.full(n, 1.0 / n, np.float32),
        "s": np.float32(n_in / n), "alpha": np.float32(alpha), "match_of_col": match,
        "X": f32(x), "Y": f32(y), "FX": f32(fx), "FY": f32(fy),
    }


def make_symmetric_problem(n=64, group_size=8, outlier_frac=0.2, feat_noise=0.05, pos_noise=0.02, dim=32,
                           alpha=1.0, seed=0):
    """A partial FGW problem whose features are ambiguous: nodes come in groups of ``group_size`` that share one
    feature (as on walls, floors, repeated furniture), so C^PQ cannot tell the nodes of a group apart and only
    the geometric term ``alpha ||x_i - x_j||`` of the intra costs can. Same keys as :func:`make_pfgw_problem`
    (outliers get features of random groups, so they look like inliers)."""
    rng = np.random.default_rng(seed)
    groups = max(1, n // group_size)
    centers = rng.normal(size=(groups, dim))
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    x = rng.normal(size=(n, 3))
    fx = centers[np.arange(n) % groups]
    n_in = int(round(n * (1 - outlier_frac)))
    rows = rng.permutation(n)[:n_in]
    y = np.concatenate([x[rows] + pos_noise * rng.normal(size=(n_in, 3)), 1.5 * rng.normal(size=(n - n_in, 3))])
    fy = np.concatenate([fx[rows], centers[rng.integers(0, groups, n - n_in)]])
    fy = fy + feat_noise / np.sqrt(dim) * rng.normal(size=fy.shape)
    fy /= np.linalg.norm(fy, axis=1, keepdims=True)
    return _problem(rng, x, fx, y, fy, rows, alpha)


def recovered_fraction(plan, match_of_col) -> float:
    """Fraction of inlier columns j whose argmax over rows of the plan is match_of_col[j]."""
    plan = np.asarray(plan)
    inl = np.asarray(match_of_col) >= 0
    if not inl.any():
        return float("nan")
    return float(np.mean(plan.argmax(0)[inl] == np.asarray(match_of_col)[inl]))
