"""Test problems shared by the solver tests (synthetic, with known answers)."""

from __future__ import annotations

import numpy as np


def noisy_copy(n=64, m=None, outlier_frac=0.0, feat_noise=0.6, pos_noise=0.02, dim=16, seed=0):
    """A point set with unit features and a noisy permuted copy with outliers.

    Returns (X (n,3), F (n,dim), Y (m,3), G (m,dim), match_of_col (m,) int, -1 for outliers).
    """
    rng = np.random.default_rng(seed)
    m = n if m is None else m
    x = rng.normal(size=(n, 3))
    f = rng.normal(size=(n, dim))
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    n_in = int(round(m * (1 - outlier_frac)))
    rows = rng.permutation(n)[:n_in]
    y = x[rows] + pos_noise * rng.normal(size=(n_in, 3))
    g = f[rows] + feat_noise / np.sqrt(dim) * rng.normal(size=(n_in, dim))
    y = np.concatenate([y, 1.5 * rng.normal(size=(m - n_in, 3))])
    g = np.concatenate([g, rng.normal(size=(m - n_in, dim))])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    match = np.concatenate([rows, -np.ones(m - n_in, int)])
    perm = rng.permutation(m)
    return (x.astype(np.float32), f.astype(np.float32), y[perm].astype(np.float32), g[perm].astype(np.float32),
            match[perm])


def recovered(plan, match_of_col):
    plan = np.asarray(plan)
    inl = match_of_col >= 0
    return float(np.mean(plan.argmax(0)[inl] == match_of_col[inl]))


def cdist(a, b):
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
