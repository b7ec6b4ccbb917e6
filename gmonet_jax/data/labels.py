"""Ground-truth labels computed on the host under the GT transform (numpy + SciPy cKDTree).

* :func:`overlap_ratio` - fraction of src points whose nearest ref point lies within a radius (SOURCES.md).
* :func:`fine_overlap_labels` - per fine point: has a partner in the other cloud within ``overlap_radius``.
* :func:`superpoint_patches` - each fine point to its nearest superpoint; a patch = the k nearest assigned points.
* :func:`patch_overlap` - GT overlap ratio between superpoint patches (GeoTransformer's definition: mean over the
  two sides of the fraction of patch points with a partner within ``matching_radius``), computed sparsely for
  pairs whose patches can touch and scattered into a dense (Nc, Nc) matrix.
* :func:`fine_correspondences` - GT fine correspondences within ``matching_radius``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.geometry import apply_transform

try:  # optional numba kernels (pyramid's fast path)
    from gmonet_jax.data._grid_search import dense_pair_incidences as _dense_pair_incidences
    from gmonet_jax.data._grid_search import grid_close_pairs as _grid_close_pairs
    from gmonet_jax.data._grid_search import grid_radius_neighbors as _grid_radius_neighbors
    from gmonet_jax.data._grid_search import pair_incidences as _pair_incidences
    from gmonet_jax.data._grid_search import superpoint_patch_table as _patch_table
except ImportError:  # pragma: no cover - numba missing: cKDTree and numpy only
    _grid_close_pairs = _grid_radius_neighbors = _pair_incidences = _dense_pair_incidences = _patch_table = None


def _workers(num_queries: int) -> int:
    """cKDTree query threads: 1 for small query sets (thread start-up costs more than it saves; the loader
    already runs pairs in parallel), all cores for large ones."""
    return -1 if num_queries > 100_000 else 1


def overlap_ratio(src: np.ndarray, ref: np.ndarray, transform: np.ndarray, radius: float) -> float:
    """Fraction of src points whose nearest ref point, after ``src -> T src``, lies within ``radius``.

    src: (N, 3); ref: (M, 3); transform: (4, 4) src -> ref. The definition of SOURCES.md (3.75 cm on 3DMatch).
    """
    if len(src) == 0 or len(ref) == 0:
        return 0.0
    moved = apply_transform(np.asarray(src, np.float64), np.asarray(transform, np.float64))
    dist, _ = cKDTree(ref).query(moved, k=1, distance_upper_bound=radius, workers=_workers(len(moved)))
    return float(np.mean(np.isfinite(dist)))


def nearest_within(query: np.ndarray, tree: cKDTree, radius: float) -> np.ndarray:
    """(N,) index of each query's nearest tree point within ``radius``, -1 when none."""
    if len(query) == 0:
        return np.zeros((0,), np.int64)
    dist, idx = tree.query(query, k=1, distance_upper_bound=radius, workers=_workers(len(query)))
    return np.where(np.isfinite(dist), idx, -1).astype(np.int64)


def fine_overlap_labels(ref_fine: np.ndarray, src_fine_in_ref: np.ndarray, radius: float,
                        ref_tree: cKDTree | None = None, src_tree: cKDTree | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Overlap labels: ((M,), (N,)) bool, point has a partner in the other cloud within ``radius``.

    ref_fine: (M, 3) ref fine points; src_fine_in_ref: (N, 3) src fine points already moved by the GT transform.
    """
    ref_tree = ref_tree or cKDTree(ref_fine)
    src_tree = src_tree or cKDTree(src_fine_in_ref)
    return (nearest_within(ref_fine, src_tree, radius) >= 0,
            nearest_within(src_fine_in_ref, ref_tree, radius) >= 0)


def superpoint_patches(fine: np.ndarray, coarse: np.ndarray, k: int,
                       nearest_bound: float | None = None) -> np.ndarray:
    """Patches: (Nc, k) int indices into ``fine``; padded with ``len(fine)`` (the shadow index).

    Each fine point is assigned to its nearest superpoint; patch j holds the (up to) k assigned points nearest to
    superpoint j, sorted by distance (GeoTransformer's point-to-node partition); ties in distance keep the fine
    index order.

    nearest_bound: a bound on every fine point's nearest-superpoint distance (the pyramid gives one, see
    :func:`gmonet_jax.data.pyramid.nearest_bound`): the nearest search then runs on the numba cell list. A point
    the bound misses falls back to the KD-tree, so a wrong bound costs time, never correctness.
    """
    nf, nc = len(fine), len(coarse)
    out = np.full((nc, k), nf, dtype=np.int64)
    if nf == 0 or nc == 0:
        return out
    owner = None
    if nearest_bound is not None and _grid_radius_neighbors is not None:
        owner = _grid_radius_neighbors(fine, coarse, 1.0001 * nearest_bound, 1, nearest_bound=nearest_bound)
    if owner is None:
        dist, owner = cKDTree(coarse).query(fine, k=1, workers=_workers(nf))  # (Nf,), (Nf,)
    else:
        owner = owner[:, 0].astype(np.int64)
        miss = owner == nc
        if miss.any():
            owner[miss] = cKDTree(coarse).query(fine[miss], k=1)[1]
        # the grid gives indices only: distances in float64 from the float32 inputs, as the KD-tree computes them
        diff = np.asarray(fine, np.float64) - np.asarray(coarse, np.float64)[owner]
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    if _patch_table is not None:
        return _patch_table(owner, dist, nc, k)
    order = np.lexsort((dist, owner))  # by owner, then distance
    owner_sorted = owner[order]
    starts = np.searchsorted(owner_sorted, np.arange(nc))
    rank = np.arange(nf) - starts[owner_sorted]  # position inside its superpoint's list
    keep = rank < k
    out[owner_sorted[keep], rank[keep]] = order[keep]
    return out


def patch_overlap_from_pairs(pi: np.ndarray, qj: np.ndarray, ref_patches: np.ndarray, src_patches: np.ndarray,
                             num_ref: int, num_src: int) -> tuple[np.ndarray, np.ndarray]:
    """Sparse GT patch overlap from the close fine pairs (pi[t], qj[t]) (all pairs with |p - q| < r).

    Overlap(i, j) = 1/2 (|{p in P_i : exists q in Q_j, |p - q| < r}| / |P_i|
                        + |{q in Q_j : exists p in P_i, |p - q| < r}| / |Q_j|),
    GeoTransformer's patch overlap (the coarse-matching supervision, paper Sec. III-G). Only pairs whose patches
    touch get a row: a close pair (p, q) contributes to superpoint pair (patch(p), patch(q)); every other pair
    has overlap 0 exactly.

    ref_patches (Ncr, k), src_patches (Ncs, k): patch indices padded with num_ref resp. num_src.
    Returns (pairs (P, 2) int64 [ref superpoint, src superpoint], overlaps (P,) float64 in (0, 1]).
    """
    ncr, ncs = len(ref_patches), len(src_patches)
    empty = np.zeros((0, 2), np.int64), np.zeros((0,), np.float64)
    if num_ref == 0 or num_src == 0 or ncr == 0 or ncs == 0 or len(pi) == 0:
        return empty
    # patch membership of each fine point (-1: in no patch, i.e. assigned to a full patch)
    ref_owner = np.full(num_ref + 1, -1, np.int64)
    ref_owner[ref_patches.reshape(-1)] = np.repeat(np.arange(ncr), ref_patches.shape[1])
    src_owner = np.full(num_src + 1, -1, np.int64)
    src_owner[src_patches.reshape(-1)] = np.repeat(np.arange(ncs), src_patches.shape[1])
    ref_size = np.maximum((ref_patches < num_ref).sum(1), 1)
    src_size = np.maximum((src_patches < num_src).sum(1), 1)
    pi, qj = np.asarray(pi, np.int64), np.asarray(qj, np.int64)
    res = _dense_pair_incidences and _dense_pair_incidences(ref_owner, src_owner, pi, qj, ncr, ncs)
    if res is not None:  # compiled, one pass per side over a dense superpoint-pair table
        keys, ref_count, src_count = res
    else:
        po, qo = ref_owner[pi], src_owner[qj]
        valid = (po >= 0) & (qo >= 0)
        pi, qj, po, qo = pi[valid], qj[valid], po[valid], qo[valid]
        if _pair_incidences is not None:  # compiled: one sort by pair, distinct points counted with marks
            keys, ref_count, src_count = _pair_incidences(po, qo, pi, qj, ncs, num_ref, num_src)
        else:
            key = po * ncs + qo  # superpoint pair id
            # distinct (pair, ref point) and (pair, src point) incidences, counted per pair
            keys, ref_count = np.unique(np.unique(key * (num_ref + 1) + pi) // (num_ref + 1), return_counts=True)
            keys_s, src_count = np.unique(np.unique(key * (num_src + 1) + qj) // (num_src + 1), return_counts=True)
            assert np.array_equal(keys, keys_s)
    if len(keys) == 0:
        return empty
    ri, sj = keys // ncs, keys % ncs
    ov = 0.5 * (ref_count / ref_size[ri] + src_count / src_size[sj])
    return np.stack([ri, sj], axis=1), ov


def close_pairs(ref_fine: np.ndarray, src_fine_in_ref: np.ndarray, radius: float,
                ref_tree: cKDTree | None = None, src_tree: cKDTree | None = None, executor=None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (ref i, src j) with |ref_i - src_j| < radius: (i (P,), j (P,), distance (P,)), sorted by (i, j).

    The numba cell list (one pass over the ref points, the src points binned in cells of size ``radius``) when
    available and no trees are given; otherwise one cKDTree dual-tree pass (then sorted the same way).
    ``executor``: a thread pool that searches half of a large ref cloud (the cell-list path).
    """
    if _grid_close_pairs is not None and ref_tree is None and src_tree is None:
        res = _grid_close_pairs(ref_fine, src_fine_in_ref, radius, executor=executor)
        if res is not None:
            i, j, d2 = res
            d = np.sqrt(d2)
            keep = d < radius  # the same strict test on the Euclidean distance as the KD-tree path
            return (i, j, d) if keep.all() else (i[keep], j[keep], d[keep])
    ref_tree = ref_tree or cKDTree(np.asarray(ref_fine, np.float64))
    src_tree = src_tree or cKDTree(np.asarray(src_fine_in_ref, np.float64))
    sp = ref_tree.sparse_distance_matrix(src_tree, radius, output_type="ndarray")
    keep = sp["v"] < radius
    i, j, d = sp["i"][keep].astype(np.int64), sp["j"][keep].astype(np.int64), sp["v"][keep]
    order = np.lexsort((j, i))
    return i[order], j[order], d[order]


def patch_overlap(ref_fine: np.ndarray, src_fine_in_ref: np.ndarray, ref_patches: np.ndarray,
                  src_patches: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Sparse GT patch overlap (see :func:`patch_overlap_from_pairs`); src already moved by the GT transform."""
    pi, qj, _ = close_pairs(ref_fine, src_fine_in_ref, radius)
    return patch_overlap_from_pairs(pi, qj, ref_patches, src_patches, len(ref_fine), len(src_fine_in_ref))


def fine_correspondences(ref_fine: np.ndarray, src_fine_in_ref: np.ndarray, radius: float) -> np.ndarray:
    """GT fine correspondences: (P, 2) int64 (ref index, src index), every pair closer than ``radius``,
    sorted by distance (closest first)."""
    i, j, d = close_pairs(ref_fine, src_fine_in_ref, radius)
    order = np.argsort(d, kind="stable")
    return np.stack([i[order], j[order]], axis=1)
