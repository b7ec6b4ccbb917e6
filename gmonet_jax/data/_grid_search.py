"""Cell-list radius search compiled with numba (optional fast path of :func:`gmonet_jax.data.pyramid.radius_neighbors`).

A uniform grid of cell size ``radius`` over the support (points sorted by cell, so every (x, y) column of cells
is one contiguous run); each query scans the 3 x 3 columns around its cell. Returns the ``limit`` nearest
support points strictly within ``radius``: column 0 is always the nearest; the rest are in scan order unless
``sort`` (the reference order, sorted by distance), except that rows with more than ``limit`` candidates are
always reduced to their ``limit`` nearest. The kernel releases the GIL, so two clouds can run in two threads.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(nogil=True, cache=True)
def _search(queries, sup, order, cell_start, cell_end, origin, h, dims, radius, limit, sort, out):  # pragma: no cover
    r2 = radius * radius
    n = sup.shape[0]
    cap = 64 * limit + 64
    bd = np.empty(cap, np.float64)
    bi = np.empty(cap, np.int64)
    for q in range(queries.shape[0]):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        cx = int(np.floor((qx - origin[0]) / h))
        cy = int(np.floor((qy - origin[1]) / h))
        cz = int(np.floor((qz - origin[2]) / h))
        z0 = max(cz - 1, 0)
        z1 = min(cz + 2, dims[2])
        cnt = 0
        if z0 < z1:
            for x in range(max(cx - 1, 0), min(cx + 2, dims[0])):
                for y in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                    base = (x * dims[1] + y) * dims[2]
                    for t in range(cell_start[base + z0], cell_end[base + z1 - 1]):
                        ex = sup[t, 0] - qx
                        ey = sup[t, 1] - qy
                        ez = sup[t, 2] - qz
                        d2 = ex * ex + ey * ey + ez * ez
                        if d2 < r2:
                            if limit == 1:  # nearest only (upsampling): no buffer
                                if cnt == 0 or d2 < bd[0]:
                                    bd[0] = d2
                                    bi[0] = order[t]
                                cnt = 1
                                continue
                            if cnt == cap:  # buffer full: keep the `limit` nearest and go on
                                idx = np.argsort(bd[:cnt], kind="mergesort")[:limit]
                                bd[:limit] = bd[idx]
                                bi[:limit] = bi[idx]
                                cnt = limit
                            bd[cnt] = d2
                            bi[cnt] = order[t]
                            cnt += 1
        if limit <= 8 and (cnt > limit or sort):
            # partial selection sort: the `limit` nearest, in order, without allocating
            m = min(cnt, limit)
            for j in range(m):
                best = j
                for u in range(j + 1, cnt):
                    if bd[u] < bd[best]:
                        best = u
                bd[j], bd[best] = bd[best], bd[j]
                bi[j], bi[best] = bi[best], bi[j]
                out[q, j] = bi[j]
            cnt = m
        elif cnt > limit or (sort and cnt > 1):
            idx = np.argsort(bd[:cnt], kind="mergesort")[:limit]
            for j in range(idx.shape[0]):
                out[q, j] = bi[idx[j]]
            cnt = idx.shape[0]
        elif cnt > 0:
            best = 0
            for j in range(1, cnt):
                if bd[j] < bd[best]:
                    best = j
            out[q, 0] = bi[best]
            k = 1
            for j in range(cnt):
                if j != best:
                    out[q, k] = bi[j]
                    k += 1
        for j in range(cnt, limit):
            out[q, j] = n
    return out


MAX_CELLS = 1 << 25  # dense cell table size limit (int64 start/end arrays: 512 MiB at most ... kept far lower)


def grid_radius_neighbors(queries: np.ndarray, support: np.ndarray, radius: float, limit: int,
                          sort: bool = False, nearest_bound: float | None = None) -> np.ndarray | None:
    """(Nq, limit) int32 with shadow ``len(support)``, or None when the grid would be too large (caller falls
    back to a KD-tree).

    nearest_bound (only with ``limit == 1``): a guaranteed upper bound on every query's nearest-support distance
    (e.g. sqrt(3) x the coarse voxel when the support is the grid subsampling of the queries). Cells of that size
    still contain each query's nearest point in the 3 x 3 x 3 block around it, with fewer candidates to scan.
    """
    s = np.asarray(support, np.float64)
    q = np.ascontiguousarray(queries, dtype=np.float64)
    h = float(radius)
    if nearest_bound is not None:
        if limit != 1:
            raise ValueError("nearest_bound is only valid for limit == 1 (nearest-neighbour queries)")
        h = min(h, float(nearest_bound))
    origin = s.min(0)
    keys = np.floor((s - origin) / h).astype(np.int64)
    dims = keys.max(0) + 1
    ncell = int(np.prod(dims))
    if ncell > min(MAX_CELLS, 64 * len(s) + 4096):
        return None
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=ncell)
    end = np.cumsum(counts)
    start = end - counts
    out = np.empty((len(q), limit), np.int32)
    _search(q, np.ascontiguousarray(s[order]), order, start, end, origin, h, dims, float(radius),
            int(limit), bool(sort), out)
    return out
