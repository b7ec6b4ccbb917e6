"""Test problems shared by the solver tests (synthetic, with known answers)."""

from __future__ import annotations

import numpy as np

from gmonet_jax.solvers.synthetic import noisy_pair


def noisy_copy(n=64, m=None, outlier_frac=0.0, feat_noise=0.6, pos_noise=0.02, dim=16, seed=0):
    """A point set with unit features and a noisy permuted copy with outliers.

    Returns (X (n,3), F (n,dim), Y (m,3), G (m,dim), match_of_col (m,) int, -1 for outliers).
    """
    rng = np.random.default_rng(seed)
    m = n if m is None else m
    x, f, y, g, rows = noisy_pair(rng, n, m, outlier_frac, feat_noise, pos_noise, dim)
    match = np.concatenate([rows, -np.ones(m - len(rows), int)])
    perm = rng.permutation(m)
    return (x.astype(np.float32), f.astype(np.float32), y[perm].astype(np.float32), g[perm].astype(np.float32),
            match[perm])


def recovered(plan, match_of_col):
    plan = np.asarray(plan)
    inl = match_of_col >= 0
    return float(np.mean(plan.argmax(0)[inl] == match_of_col[inl]))


def cdist(a, b):
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
