"""Pairs of a scene's fragments (:func:`select_pairs`, in the 3DMatch and 3DLoMatch overlap bands) and their
``gt.info`` information matrices (:func:`information_matrix`)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.data.labels import overlap_ratio
from gmonet_jax.data.synthetic.config import SYNTHETIC_VERSION, SyntheticConfig
from gmonet_jax.geometry import apply_transform, inverse_transform

_INFO_MAX_POINTS = 5000  # 3DMatch gt.info is built from at most 5000 correspondences (1515 of 1623 entries)


def information_matrix(src: np.ndarray, ref: np.ndarray, transform: np.ndarray, radius: float,
                       rng: np.random.Generator, max_points: int = _INFO_MAX_POINTS) -> np.ndarray:
    """6x6 information matrix of a pair in the 3DMatch / Redwood ``gt.info`` convention.

    Correspondences: src points moved into the ref frame whose nearest ref point is within ``radius``, a
    seeded random subset of at most ``max_points`` (3DMatch caps at 5000). For each point p (ref frame) the
    Jacobian of a small motion (translation first, then rotation) is J = [I | -[p]_x]; info = sum_p J^T J, so
    info[:3, :3] = n I and e^T info e / n is the mean squared displacement of the overlap under a small error e.
    """
    moved = apply_transform(np.asarray(src, np.float64), np.asarray(transform, np.float64))
    dist, _ = cKDTree(np.asarray(ref, np.float64)).query(moved, k=1, distance_upper_bound=radius)
    p = moved[np.isfinite(dist)]
    if len(p) > max_points:
        p = p[np.sort(rng.choice(len(p), max_points, replace=False))]
    n = len(p)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    info = np.zeros((6, 6))
    info[:3, :3] = n * np.eye(3)
    cross = np.array([[0.0, z.sum(), -y.sum()], [-z.sum(), 0.0, x.sum()], [y.sum(), -x.sum(), 0.0]])
    info[:3, 3:] = cross
    info[3:, :3] = cross.T
    info[3:, 3:] = (p ** 2).sum() * np.eye(3) - p.T @ p
    return info


def _estimate_overlaps(world: list[np.ndarray], trees: list[cKDTree], radius: float, stride: int = 4
                       ) -> dict[tuple[int, int], float]:
    """Cheap overlap estimate for every pair (i < j) with intersecting bounds (every ``stride``-th src point)."""
    lo = np.stack([w.min(0) if len(w) else np.full(3, np.inf) for w in world]) - radius
    hi = np.stack([w.max(0) if len(w) else np.full(3, -np.inf) for w in world]) + radius
    out = {}
    usable = [len(w) >= 100 for w in world]  # a camera facing a nearby surface can return almost nothing
    for i in range(len(world)):
        for j in range(i + 1, len(world)):
            if not (usable[i] and usable[j]) or np.any(lo[j] > hi[i]) or np.any(lo[i] > hi[j]):
                continue
            q = world[j][::stride]
            d, _ = trees[i].query(q, k=1, distance_upper_bound=radius)
            out[(i, j)] = float(np.isfinite(d).mean())
    return out


def select_pairs(fragments: list[np.ndarray], poses: np.ndarray, cfg: SyntheticConfig,
                 rng: np.random.Generator) -> dict[str, list[tuple[int, int, float, np.ndarray]]]:
    """Pairs of one scene per band: {"high": [(ref i, src j, overlap, T_ij src->ref)], "low": [...]}.

    Overlap is :func:`gmonet_jax.data.labels.overlap_ratio` of the stored float32 fragments under
    ``T_ij = inv(P_i) @ P_j``; at most ``max_pairs_per_band`` pairs per band (seeded subset), sorted by (i, j).
    For a v2 config (:attr:`SyntheticConfig.version`) a candidate whose estimate is only near bands that are full
    already is not measured.
    """
    world = [apply_transform(f.astype(np.float64), pose) for f, pose in zip(fragments, poses, strict=True)]
    trees = [cKDTree(w) for w in world]
    est = _estimate_overlaps(world, trees, cfg.overlap_radius)
    bands = {"high": cfg.high_band, "low": cfg.low_band}
    margin = 0.05
    cand = sorted(k for k, v in est.items()
                  if any(b[0] - margin <= v < b[1] + margin for b in bands.values()))
    order = rng.permutation(len(cand))
    out: dict[str, list] = {"high": [], "low": []}
    # v2 datasets skip a candidate whose estimate can only fall in bands already full (a slow hand-held path
    # gives far more high-overlap candidates than the loop); v1 measures every candidate in turn, as it always did
    skip_full = cfg.version != SYNTHETIC_VERSION
    for idx in order:
        if all(len(v) >= cfg.max_pairs_per_band for v in out.values()):
            break
        i, j = cand[idx]
        if skip_full and all(len(out[name]) >= cfg.max_pairs_per_band for name, b in bands.items()
                             if b[0] - margin <= est[(i, j)] < b[1] + margin):
            continue
        if len(fragments[i]) == 0 or len(fragments[j]) == 0:
            continue
        t = inverse_transform(poses[i]) @ poses[j]
        ov = overlap_ratio(fragments[j], fragments[i], t, cfg.overlap_radius)
        for name, (lo, hi) in bands.items():
            if lo <= ov < hi and len(out[name]) < cfg.max_pairs_per_band:
                out[name].append((i, j, ov, t))
    return {k: sorted(v, key=lambda e: (e[0], e[1])) for k, v in out.items()}
