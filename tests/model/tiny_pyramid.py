"""A tiny random point pyramid in the ``Batch`` format, built by brute force (tests only)."""

from __future__ import annotations

import numpy as np

from gmonet_jax.data.batch import Batch


def _radius_nb(q, s, radius, k, pad_to):
    """(M, 3) queries into (N, 3) support -> (pad_to, k) sorted radius neighbours, shadow = len(s)."""
    d = np.linalg.norm(q[:, None] - s[None], axis=-1)
    out = np.full((pad_to, k), len(s), np.int32)
    for i in range(len(q)):
        (j,) = np.nonzero(d[i] <= radius)
        j = j[np.argsort(d[i, j], kind="stable")][:k]
        out[i, : len(j)] = j
    return out


def _grid_sub(p, voxel):
    key = np.floor(p / voxel).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    out = np.zeros((inv.max() + 1, 3))
    np.add.at(out, inv, p)
    return out / np.bincount(inv)[:, None]


def cloud_levels(points, voxel, num_levels):
    levels = [_grid_sub(points, voxel)]
    for l in range(1, num_levels):
        levels.append(_grid_sub(levels[-1], voxel * 2**l))
    return levels


def make_pyramid(clouds, voxel, radius, k, budgets=None, k_up=4, seed=0) -> Batch:
    """clouds: two lists of per-level (n_l, 3) arrays (ref, src). budgets: per-level padded sizes."""
    num_levels = len(clouds[0])
    if budgets is None:
        budgets = [max(len(c[l]) for c in clouds) for l in range(num_levels)]
    pts, nbs, subs, ups = [], [], [], []
    for l in range(num_levels):
        r = radius * 2**l
        p = np.zeros((2, budgets[l], 3), np.float32)
        nb = np.zeros((2, budgets[l], k), np.int32)
        sb = np.zeros((2, budgets[l + 1], k), np.int32) if l + 1 < num_levels else None
        up = np.zeros((2, budgets[l], k_up), np.int32) if l + 1 < num_levels else None
        for c in range(2):
            cur = clouds[c][l]
            p[c, : len(cur)] = cur
            nb[c] = _radius_nb(cur, cur, r, k, budgets[l])
            if sb is not None:
                nxt = clouds[c][l + 1]
                sb[c] = _radius_nb(nxt, cur, r, k, budgets[l + 1])
                up[c] = _radius_nb(cur, nxt, 2 * r, k_up, budgets[l])
        pts.append(p)
        nbs.append(nb)
        if sb is not None:
            subs.append(sb)
            ups.append(up)
    lengths = np.array([[len(clouds[c][l]) for l in range(num_levels)] for c in range(2)], np.int32)
    nf, nc = budgets[1], budgets[-1]
    return Batch(
        points=tuple(pts), lengths=lengths, neighbors=tuple(nbs), subsampling=tuple(subs),
        upsampling=tuple(ups), transform=np.eye(4, dtype=np.float32),
        fine_overlap=np.zeros((2, nf), np.float32), patches=np.zeros((2, nc, 4), np.int32),
        patch_overlap=np.zeros((nc, nc), np.float32), corr=np.zeros((8, 2), np.int32),
        corr_mask=np.zeros((8,), bool),
    )


def random_pair(n=300, num_levels=3, voxel=0.05, radius=0.125, k=16, seed=0, transform_src=None,
                budgets=None):
    """Two random clouds in a (1 m)^3 box (the source is the reference jittered) -> (Batch, clouds)."""
    rng = np.random.default_rng(seed)
    ref = rng.uniform(0, 1, size=(n, 3))
    src = ref[rng.permutation(n)[: int(0.8 * n)]] + rng.normal(scale=0.01, size=(int(0.8 * n), 3))
    if transform_src is not None:
        src = src @ transform_src[:3, :3].T + transform_src[:3, 3]
    clouds = [cloud_levels(ref, voxel, num_levels), cloud_levels(src, voxel, num_levels)]
    return make_pyramid(clouds, voxel, radius, k, budgets=budgets), clouds
