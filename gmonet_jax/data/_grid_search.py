"""Cell-list radius search compiled with numba (fast path of :func:`gmonet_jax.data.pyramid.radius_neighbors`).

A uniform grid of cell size ``radius`` over the support (points sorted by cell, so the 3 cells of every (x, y)
column around a query are one contiguous run). The queries are binned into the same cells (a counting sort; with
few queries per occupied cell, into cells of 2 x 2 x 2 support cells: ``CellGrid.cell_factor``); for each
occupied query cell the block of support cells its queries can reach (3 x 3 x 3, or 4 x 4 x 4) is gathered once
into contiguous coordinate arrays, and each of the cell's queries then computes its distances to the block in
one vectorised loop and compacts the hits branch-free (every candidate is stored, the count advances only when
d^2 < r^2, the exact strict test in float64). Gathering per cell instead of scanning the support per query
halved the level-0 upsampling search and cut the level-0 neighbour search by a quarter (docs/benchmarks.md,
Data pipeline).

Result per query: the ``limit`` nearest support points strictly within ``radius``, ties broken by the smaller
support index (a canonical answer, independent of the scan order). Column 0 is always the nearest; the other
columns are in scan order unless ``sort`` (sorted by (distance, index), the reference order). Rows with more
candidates than ``limit`` are reduced by an in-place quickselect. With ``limit == 1`` (nearest neighbour) only
the best (distance, index) is kept and the cells have the size of the nearest-distance bound when one is given.

The kernels release the GIL (the two clouds of a pair run in two threads) and are cached on disk
(``cache=True``), so a new process loads them instead of compiling.
"""

from __future__ import annotations

import numba as nb
import numpy as np

MAX_CELLS = 1 << 25  # dense cell table size limit (a KD-tree takes over beyond it)


@nb.njit(nogil=True, cache=True)
def _less(da, ia, db, ib):  # pragma: no cover - compiled
    return da < db or (da == db and ia < ib)


@nb.njit(nogil=True, cache=True)
def _select(bd, bi, cnt, k):  # pragma: no cover - compiled
    """Quickselect: rearrange bd/bi[:cnt] so the first k are the k smallest by (distance, index)."""
    lo, hi = 0, cnt - 1
    kk = k - 1
    while lo < hi:
        mid = (lo + hi) // 2
        # median of three as pivot
        a, b, c = lo, mid, hi
        if _less(bd[b], bi[b], bd[a], bi[a]):
            a, b = b, a
        if _less(bd[c], bi[c], bd[b], bi[b]):
            b, c = c, b
            if _less(bd[b], bi[b], bd[a], bi[a]):
                a, b = b, a
        pd, pi = bd[b], bi[b]
        i, j = lo, hi
        while i <= j:
            while _less(bd[i], bi[i], pd, pi):
                i += 1
            while _less(pd, pi, bd[j], bi[j]):
                j -= 1
            if i <= j:
                bd[i], bd[j] = bd[j], bd[i]
                bi[i], bi[j] = bi[j], bi[i]
                i += 1
                j -= 1
        if kk <= j:
            hi = j
        elif kk >= i:
            lo = i
        else:
            break


@nb.njit(nogil=True, cache=True)
def _qdims(dims, f):  # pragma: no cover - compiled
    """Dims of the query grid: cells of f x f x f support cells, covering the support grid extended by one cell."""
    return (dims[0] + 1) // f + 1, (dims[1] + 1) // f + 1, (dims[2] + 1) // f + 1


@nb.njit(nogil=True, cache=True)
def _bin_queries(queries, origin, h, dims, f=1):  # pragma: no cover - compiled
    """Counting sort of the queries by cell, in the grid extended by one cell on every side (a query further out
    has no support point within one cell: key = the extended cell count, "out of reach").
    Returns (query order (Nq,), cell starts (ncell_ext + 2,)): cell c's queries are order[starts[c]:starts[c+1]]."""
    nq = queries.shape[0]
    e0, e1, e2 = _qdims(dims, f)
    ncell = e0 * e1 * e2
    key = np.empty(nq, np.int64)
    counts = np.zeros(ncell + 1, np.int64)
    hf = h * f
    for q in range(nq):
        cx = int(np.floor((queries[q, 0] - origin[0] + h) / hf))
        cy = int(np.floor((queries[q, 1] - origin[1] + h) / hf))
        cz = int(np.floor((queries[q, 2] - origin[2] + h) / hf))
        if cx < 0 or cy < 0 or cz < 0 or cx >= e0 or cy >= e1 or cz >= e2:
            k = ncell
        else:
            k = (cx * e1 + cy) * e2 + cz
        key[q] = k
        counts[k] += 1
    starts = np.empty(ncell + 2, np.int64)
    acc = 0
    for c in range(ncell + 1):
        starts[c] = acc
        acc += counts[c]
    starts[ncell + 1] = acc
    pos = starts[:-1].copy()
    order = np.empty(nq, np.int64)
    for q in range(nq):
        order[pos[key[q]]] = q
        pos[key[q]] += 1
    return order, starts


# nnan/ninf/nsz let LLVM vectorise the distance loop and its minimum; no reassociation or contraction, so every
# squared distance is computed exactly as in the reference order (the strict d^2 < r^2 test is exact)
_FAST = {"nnan", "ninf", "nsz"}


@nb.njit(nogil=True, cache=True, fastmath=_FAST)
def _block_d2(m, xs, ys, zs, qx, qy, qz, d2, r2):  # pragma: no cover - compiled
    """Squared distances of the ``m`` gathered points to the query into ``d2``; returns how many are < r^2."""
    cnt = 0
    for k in range(m):
        ex = xs[k] - qx
        ey = ys[k] - qy
        ez = zs[k] - qz
        dk = ex * ex + ey * ey + ez * ez
        d2[k] = dk
        cnt += dk < r2
    return cnt


@nb.njit(nogil=True, cache=True, fastmath=_FAST)
def _neighbour_row(q, m, ids, d2, r2, n, limit, sort, bd, bi, out):  # pragma: no cover - compiled
    """Row ``q`` of :func:`_search` from the block's distances: the ``limit`` nearest within the radius (shadow n)."""
    if limit == 1:  # nearest only: the minimum distance (a vectorised reduction), then the smallest index at it
        mn = r2
        for k in range(m):
            mn = min(mn, d2[k])
        bj = n
        if mn < r2:
            for k in range(m):
                if d2[k] == mn and ids[k] < bj:
                    bj = ids[k]
        out[q, 0] = bj
        return
    cnt = 0
    for k in range(m):  # branch-free compaction: store every candidate, advance when inside
        bd[cnt] = d2[k]
        bi[cnt] = ids[k]
        cnt += d2[k] < r2
    if cnt > limit:
        _select(bd, bi, cnt, limit)
        cnt = limit
    if cnt > 1:
        if sort:  # insertion sort by (distance, index)
            for j in range(1, cnt):
                d, i = bd[j], bi[j]
                v = j - 1
                while v >= 0 and _less(d, i, bd[v], bi[v]):
                    bd[v + 1] = bd[v]
                    bi[v + 1] = bi[v]
                    v -= 1
                bd[v + 1] = d
                bi[v + 1] = i
        else:  # the nearest to column 0 (branch-free)
            best = 0
            b2, bj = bd[0], bi[0]
            for j in range(1, cnt):
                dj, ij = bd[j], bi[j]
                better = (dj < b2) | ((dj == b2) & (ij < bj))
                best = j if better else best
                b2 = dj if better else b2
                bj = ij if better else bj
            bd[0], bd[best] = bd[best], bd[0]
            bi[0], bi[best] = bi[best], bi[0]
    for j in range(cnt):
        out[q, j] = bi[j]
    for j in range(cnt, limit):
        out[q, j] = n


@nb.njit(nogil=True, cache=True)
def _pair_row(q, m, ids, d2, r2, first, qi, sj, dd):  # pragma: no cover - compiled
    """Row ``q`` of :func:`_pairs`: its hits written from offset ``first``, by support index."""
    w = first
    for k in range(m):
        if d2[k] < r2:
            j, d = ids[k], d2[k]
            v = w - 1  # insertion by support index (rows are short)
            while v >= first and sj[v] > j:
                sj[v + 1] = sj[v]
                dd[v + 1] = dd[v]
                v -= 1
            sj[v + 1] = j
            dd[v + 1] = d
            qi[w] = q
            w += 1


_NEIGHBOURS, _COUNT, _WRITE = 0, 1, 2  # what _scan does with each query's block distances


@nb.njit(nogil=True, cache=True, fastmath=_FAST)
def _scan(mode, queries, sx, sy, sz, order, cell_start, cell_end, dims, f, r2, qorder, qstarts,
          limit, sort, out, counts, offsets, qi, sj, dd):  # pragma: no cover - compiled
    """The one pass over the occupied query cells: gather a cell's block once, then per query its distances and,
    by ``mode``, its neighbour row (``out``), its hit count (``counts``) or its hits (at ``offsets``)."""
    n = sx.shape[0]
    qd0, qd1, qd2 = _qdims(dims, f)
    ncell = qd0 * qd1 * qd2
    xs, ys, zs, ids, d2 = _block_buffers(n)
    scratch = max(n, 1) if mode == _NEIGHBOURS else 1
    bd = np.empty(scratch)
    bi = np.empty(scratch, np.int64)
    for c in range(ncell):
        u0, u1 = qstarts[c], qstarts[c + 1]
        if u0 == u1:
            continue
        m = _gather(c, qd1, qd2, f, sx, sy, sz, order, cell_start, cell_end, dims, xs, ys, zs, ids)
        for u in range(u0, u1):
            q = qorder[u]
            cnt = _block_d2(m, xs, ys, zs, queries[q, 0], queries[q, 1], queries[q, 2], d2, r2)
            if mode == _COUNT:
                counts[q] = cnt
            elif mode == _WRITE:
                _pair_row(q, m, ids, d2, r2, offsets[q], qi, sj, dd)
            else:
                _neighbour_row(q, m, ids, d2, r2, n, limit, sort, bd, bi, out)


@nb.njit(nogil=True, cache=True)
def _search(queries, sx, sy, sz, order, cell_start, cell_end, origin, h, dims, radius, limit, sort,
            out, f):  # pragma: no cover - compiled
    """Every query's ``limit`` nearest support points within ``radius`` into ``out`` (shadow = support size)."""
    n = sx.shape[0]
    qorder, qstarts = _bin_queries(queries, origin, h, dims, f)
    qd0, qd1, qd2 = _qdims(dims, f)
    ncell = qd0 * qd1 * qd2
    for u in range(qstarts[ncell], qstarts[ncell + 1]):  # out of reach: no neighbours
        q = qorder[u]
        for j in range(limit):
            out[q, j] = n
    empty_i = np.empty(0, np.int64)
    _scan(_NEIGHBOURS, queries, sx, sy, sz, order, cell_start, cell_end, dims, f, radius * radius, qorder, qstarts,
          limit, sort, out, empty_i, empty_i, empty_i, empty_i, np.empty(0, np.float64))
    return out


@nb.njit(nogil=True, cache=True)
def _flat_cell_keys(p, origin, h):  # pragma: no cover - compiled
    """Cell of every point in a dense grid of cells of size ``h`` from ``origin`` (negative keys clamped to 0):
    (flat cell index (N,) int64, grid dims (3,) int64). The key arithmetic keeps the inputs' dtype (float32
    for the grid subsampling, whose keys must equal numpy's float32 ``floor((p - origin) / v)``)."""
    n = p.shape[0]
    keys = np.empty((n, 3), np.int64)
    dims = np.ones(3, np.int64)
    for t in range(n):
        for d in range(3):
            k = max(int(np.floor((p[t, d] - origin[d]) / h)), 0)
            keys[t, d] = k
            dims[d] = max(dims[d], k + 1)
    flat = np.empty(n, np.int64)
    for t in range(n):
        flat[t] = (keys[t, 0] * dims[1] + keys[t, 1]) * dims[2] + keys[t, 2]
    return flat, dims


@nb.njit(nogil=True, cache=True)
def _build(s, origin, h):  # pragma: no cover - compiled
    """Cell list of the support: (x, y, z of the points sorted by cell (stable), order, cell start, cell end, dims,
    number of occupied cells)."""
    n = s.shape[0]
    flat, dims = _flat_cell_keys(s, origin, h)
    ncell = dims[0] * dims[1] * dims[2]
    end = np.zeros(ncell, np.int64)
    for t in range(n):
        end[flat[t]] += 1
    start = np.empty(ncell, np.int64)
    acc = 0
    occupied = 0
    for c in range(ncell):
        start[c] = acc
        occupied += end[c] > 0
        acc += end[c]
        end[c] = start[c]
    order = np.empty(n, np.int64)
    sx = np.empty(n, np.float64)
    sy = np.empty(n, np.float64)
    sz = np.empty(n, np.float64)
    for t in range(n):  # counting sort: stable, so points of one cell stay in index order
        u = end[flat[t]]
        end[flat[t]] = u + 1
        order[u] = t
        sx[u] = s[t, 0]
        sy[u] = s[t, 1]
        sz[u] = s[t, 2]
    return sx, sy, sz, order, start, end, dims, occupied


@nb.njit(nogil=True, cache=True)
def _extent(s):  # pragma: no cover - compiled
    """Per-axis (min, max) in float64, one pass (numpy's axis-0 reductions of an (N, 3) array are slow)."""
    lo = np.empty(3, np.float64)
    hi = np.empty(3, np.float64)
    for d in range(3):
        lo[d] = s[0, d]
        hi[d] = s[0, d]
    for t in range(1, s.shape[0]):
        for d in range(3):
            v = s[t, d]
            if v < lo[d]:
                lo[d] = v
            if v > hi[d]:
                hi[d] = v
    return lo, hi


@nb.njit(nogil=True, cache=True)
def _block_buffers(n):  # pragma: no cover - compiled
    """Scratch for one gathered block (x, y, z, support index, squared distance), sized once to the support: a
    block never holds more, and arrays reallocated inside a numba loop are slow to access."""
    cap = max(n, 1)
    return np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap, np.int64), np.empty(cap)


@nb.njit(nogil=True, cache=True)
def _gather(c, qd1, qd2, f, sx, sy, sz, order, cell_start, cell_end, dims, xs, ys, zs, ids):  # pragma: no cover
    """Copy the support points that any query of query cell ``c`` (see _bin_queries) can reach - support cells
    Q f - 2 .. Q f + f - 1 on each axis - into xs/ys/zs/ids; returns the count."""
    qz = c % qd2
    qy = (c // qd2) % qd1
    qx = c // (qd1 * qd2)
    z0 = max(qz * f - 2, 0)
    z1 = min(qz * f + f, dims[2])
    m = 0
    if z0 < z1:
        for x in range(max(qx * f - 2, 0), min(qx * f + f, dims[0])):
            for y in range(max(qy * f - 2, 0), min(qy * f + f, dims[1])):
                base = (x * dims[1] + y) * dims[2]
                for t in range(cell_start[base + z0], cell_end[base + z1 - 1]):
                    xs[m] = sx[t]
                    ys[m] = sy[t]
                    zs[m] = sz[t]
                    ids[m] = order[t]
                    m += 1
    return m


@nb.njit(nogil=True, cache=True)
def _pairs(queries, sx, sy, sz, order, cell_start, cell_end, origin, h, dims, radius, f):  # pragma: no cover
    """Every (query i, support j) with d^2 < r^2, grouped by query, support index ascending within a query.

    Two passes over the query cells (count, then write at each query's offset), each gathering a cell's 3 x 3 x 3
    block once; the outputs are allocated once at their final size."""
    r2 = radius * radius
    nq = queries.shape[0]
    qorder, qstarts = _bin_queries(queries, origin, h, dims, f)
    counts = np.zeros(nq, np.int64)
    offsets = np.zeros(nq, np.int64)
    no_rows = np.empty((0, 1), np.int32)
    empty_i = np.empty(0, np.int64)
    _scan(_COUNT, queries, sx, sy, sz, order, cell_start, cell_end, dims, f, r2, qorder, qstarts, 0, False,
          no_rows, counts, offsets, empty_i, empty_i, np.empty(0, np.float64))
    acc = 0
    for q in range(nq):
        offsets[q] = acc
        acc += counts[q]
    qi = np.empty(acc, np.int64)
    sj = np.empty(acc, np.int64)
    dd = np.empty(acc, np.float64)
    _scan(_WRITE, queries, sx, sy, sz, order, cell_start, cell_end, dims, f, r2, qorder, qstarts, 0, False,
          no_rows, counts, offsets, qi, sj, dd)
    return qi, sj, dd


@nb.njit(nogil=True, cache=True)
def _patches(owner, dist, nc, k):  # pragma: no cover - compiled
    """(nc, k) patches: per superpoint, its assigned fine points by (distance, index), first k, padded with the
    fine count. Stable counting sort by owner, then a stable insertion sort by distance inside each group
    (= ``np.lexsort((dist, owner))``)."""
    nf = owner.shape[0]
    out = np.full((nc, k), nf, np.int64)
    start = np.zeros(nc + 1, np.int64)
    for t in range(nf):
        start[owner[t] + 1] += 1
    for c in range(nc):
        start[c + 1] += start[c]
    pos = start[:-1].copy()
    idx = np.empty(nf, np.int64)
    for t in range(nf):
        idx[pos[owner[t]]] = t
        pos[owner[t]] += 1
    for c in range(nc):
        a, b = start[c], start[c + 1]
        for u in range(a + 1, b):  # stable insertion sort by distance
            t = idx[u]
            d = dist[t]
            v = u - 1
            while v >= a and dist[idx[v]] > d:
                idx[v + 1] = idx[v]
                v -= 1
            idx[v + 1] = t
        for u in range(a, min(b, a + k)):
            out[c, u - a] = idx[u]
    return out


@nb.njit(nogil=True, cache=True)
def _pair_incidences(po, qo, pi, qj, ncs, num_ref, num_src):  # pragma: no cover - compiled
    """Per superpoint pair key = po * ncs + qo (ascending): (keys, distinct ref points, distinct src points)."""
    t_n = po.shape[0]
    key = po * ncs + qo
    srt = np.argsort(key, kind="mergesort")
    keys = np.empty(t_n, np.int64)
    rc = np.empty(t_n, np.int64)
    sc = np.empty(t_n, np.int64)
    seen_r = np.full(num_ref + 1, -1, np.int64)  # the last group that counted this ref point
    seen_s = np.full(num_src + 1, -1, np.int64)
    g = -1
    prev = -1
    for u in range(t_n):
        t = srt[u]
        kk = key[t]
        if kk != prev:
            g += 1
            keys[g] = kk
            rc[g] = 0
            sc[g] = 0
            prev = kk
        if seen_r[pi[t]] != g:
            seen_r[pi[t]] = g
            rc[g] += 1
        if seen_s[qj[t]] != g:
            seen_s[qj[t]] = g
            sc[g] += 1
    return keys[: g + 1], rc[: g + 1], sc[: g + 1]


@nb.njit(nogil=True, cache=True)
def _counting_order(values, n):  # pragma: no cover - compiled
    """A stable order of ``values`` (ints in [0, n]) by value: a counting sort, O(len + n)."""
    start = np.zeros(n + 2, np.int64)
    for v in values:
        start[v + 1] += 1
    for c in range(n + 1):
        start[c + 1] += start[c]
    order = np.empty(values.shape[0], np.int64)
    for t in range(values.shape[0]):
        order[start[values[t]]] = t
        start[values[t]] += 1
    return order


@nb.njit(nogil=True, cache=True)
def _pair_incidences_dense(ref_owner, src_owner, pi, qj, ncr, ncs):  # pragma: no cover - compiled
    """Distinct ref / src points per superpoint pair (patch(p), patch(q)) over the close pairs (pi, qj), with a
    dense (ncr x ncs) table instead of a sort by key: the pairs are visited grouped by ref point (then by src
    point), and a point counts once per superpoint pair (the table remembers the last point that counted).
    Pairs with a point in no patch (owner -1) are skipped. O(pairs + points + ncr * ncs)."""
    size = ncr * ncs
    rc = _distinct_per_pair(_counting_order(pi, ref_owner.shape[0]), pi, ref_owner, src_owner, pi, qj, ncs, size)
    sc = _distinct_per_pair(_counting_order(qj, src_owner.shape[0]), qj, ref_owner, src_owner, pi, qj, ncs, size)
    keys = np.flatnonzero(rc)
    return keys, rc[keys], sc[keys]


@nb.njit(nogil=True, cache=True)
def _distinct_per_pair(order, point, ref_owner, src_owner, pi, qj, ncs, size):  # pragma: no cover - compiled
    """Per superpoint pair, the number of distinct ``point[t]`` over the close pairs t (visited in ``order``,
    grouped by that point, so a repeat is always the last one counted)."""
    counts = np.zeros(size, np.int64)
    last = np.full(size, -1, np.int64)
    for t in order:
        a, b = ref_owner[pi[t]], src_owner[qj[t]]
        if a >= 0 and b >= 0:
            k = a * ncs + b
            if last[k] != point[t]:
                last[k] = point[t]
                counts[k] += 1
    return counts


DENSE_PAIR_TABLE = 1 << 24  # superpoint pairs up to which the dense incidence table is used


def superpoint_patch_table(owner: np.ndarray, dist: np.ndarray, num_superpoints: int, k: int) -> np.ndarray:
    """Compiled :func:`gmonet_jax.data.labels.superpoint_patches` core (owner/dist of every fine point)."""
    return _patches(np.ascontiguousarray(owner, np.int64), np.ascontiguousarray(dist, np.float64),
                    int(num_superpoints), int(k))


def pair_incidences(po, qo, pi, qj, ncs: int, num_ref: int, num_src: int):
    """Compiled core of :func:`gmonet_jax.data.labels.patch_overlap_from_pairs`."""
    c = lambda a: np.ascontiguousarray(a, np.int64)  # noqa: E731
    return _pair_incidences(c(po), c(qo), c(pi), c(qj), int(ncs), int(num_ref), int(num_src))


def dense_pair_incidences(ref_owner, src_owner, pi, qj, ncr: int, ncs: int):
    """Compiled core of :func:`gmonet_jax.data.labels.patch_overlap_from_pairs` for ncr x ncs up to
    :data:`DENSE_PAIR_TABLE` (owners: patch of each fine point, -1 for none); None above it."""
    if ncr * ncs > DENSE_PAIR_TABLE:
        return None
    c = lambda a: np.ascontiguousarray(a, np.int64)  # noqa: E731
    return _pair_incidences_dense(c(ref_owner), c(src_owner), c(pi), c(qj), int(ncr), int(ncs))


class CellGrid:
    """A support cloud binned into cells of size ``h``, reusable for every radius search with radius <= h (a
    query's 3 x 3 x 3 block of cells holds every point within h) and nearest searches whose nearest distance is
    guaranteed <= h (``nearest_bound``)."""

    __slots__ = ("n", "h", "origin", "sx", "sy", "sz", "order", "start", "end", "dims", "occupied")

    def __init__(self, support: np.ndarray, h: float):
        s = np.ascontiguousarray(support, dtype=np.float64)
        self.n, self.h = len(s), float(h)
        self.origin = _extent(s)[0]
        (self.sx, self.sy, self.sz, self.order, self.start, self.end, self.dims,
         self.occupied) = _build(s, self.origin, self.h)

    def cell_factor(self, num_queries: int) -> int:
        """Query cells of 1 or 2 support cells a side: with few queries per occupied cell (coarse queries into
        a fine support, or two clouds of one density) a query cell of 2 x 2 x 2 gathers its 4 x 4 x 4 block once
        for ~8x as many queries, which pays for the larger block (measured: docs/benchmarks.md, Pipeline)."""
        return 2 if num_queries < 3 * self.occupied else 1

    @staticmethod
    def fits(support: np.ndarray, h: float) -> bool:
        """Whether the dense cell table stays small (otherwise use a KD-tree)."""
        if len(support) == 0:
            return False
        lo, hi = _extent(np.ascontiguousarray(support))
        ext = hi - lo
        ncell = np.prod(np.floor(ext / float(h)) + 2)
        return bool(np.isfinite(ncell) and ncell <= min(MAX_CELLS, 64 * len(support) + 4096))

    def query(self, queries: np.ndarray, radius: float, limit: int, sort: bool = False,
              nearest_bound: float | None = None, cell_factor: int | None = None) -> np.ndarray:
        reach = radius if nearest_bound is None or limit != 1 else min(radius, nearest_bound)
        if reach > self.h:
            raise ValueError(f"radius {radius} exceeds the cell size {self.h} of this grid")
        q = np.ascontiguousarray(queries, dtype=np.float64)
        out = np.empty((len(q), int(limit)), np.int32)
        _search(q, self.sx, self.sy, self.sz, self.order, self.start, self.end, self.origin, self.h, self.dims,
                float(radius), int(limit), bool(sort), out, int(cell_factor or self.cell_factor(len(q))))
        return out


def grid_radius_neighbors(queries: np.ndarray, support: np.ndarray, radius: float, limit: int,
                          sort: bool = False, nearest_bound: float | None = None) -> np.ndarray | None:
    """(Nq, limit) int32 with shadow ``len(support)``, or None when the grid would be too large (caller falls
    back to a KD-tree).

    nearest_bound (only with ``limit == 1``): a guaranteed upper bound on every query's nearest-support distance
    (e.g. sqrt(3) x the coarse voxel when the support is the grid subsampling of the queries). Cells of that size
    still contain each query's nearest point in the 3 x 3 x 3 block around it, with fewer candidates to scan.
    """
    h = float(radius)
    if nearest_bound is not None:
        if limit != 1:
            raise ValueError("nearest_bound is only valid for limit == 1 (nearest-neighbour queries)")
        h = min(h, float(nearest_bound))
    if not CellGrid.fits(support, h):
        return None
    return CellGrid(support, h).query(queries, radius, limit, sort=sort, nearest_bound=nearest_bound)


def grid_close_pairs(queries: np.ndarray, support: np.ndarray, radius: float, cell_factor: int | None = None,
                     executor=None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """All (query i, support j) with |q_i - s_j| < radius as (i, j, squared distance) int64/int64/float64,
    sorted by (i, j); None when the grid would be too large (caller falls back to a KD-tree).

    ``executor``: a ``concurrent.futures`` executor; the second half of a large query set (> 8192) is then
    searched on it while this thread searches the first (the kernel releases the GIL)."""
    if len(queries) == 0 or len(support) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64)
    if not CellGrid.fits(support, radius):
        return None
    g = CellGrid(support, radius)
    q = np.ascontiguousarray(queries, dtype=np.float64)

    def search(part):
        return _pairs(part, g.sx, g.sy, g.sz, g.order, g.start, g.end, g.origin, g.h, g.dims, float(radius),
                      int(cell_factor or g.cell_factor(len(part))))

    if executor is None or len(q) <= 8192:
        return search(q)
    half = len(q) // 2
    later = executor.submit(search, q[half:])
    i0, j0, d0 = search(q[:half])
    i1, j1, d1 = later.result()
    return np.concatenate([i0, i1 + half]), np.concatenate([j0, j1]), np.concatenate([d0, d1])


@nb.njit(nogil=True, cache=True)
def _voxel_means(p, origin, v, max_cells):  # pragma: no cover - compiled
    """Voxel barycenters of float32 points p (voxel keys in float32 arithmetic, exactly as numpy's
    ``floor((p - origin) / v)``), ascending voxel key; float32 sums in point order times float32(1 / count), as
    the reference's C++ grid subsampling computes them (a float64 mean differs by ~5e-7, enough to move a
    boundary point into another voxel one level up).
    Returns an empty (0, 3) array when the dense voxel table would exceed ``max_cells`` (caller falls back)."""
    n = p.shape[0]
    flat, dims = _flat_cell_keys(p, origin, v)
    ncell = dims[0] * dims[1] * dims[2]
    if ncell > max_cells:
        return np.zeros((0, 3), np.float32)
    rank = np.zeros(ncell, np.int64)
    for t in range(n):
        rank[flat[t]] = 1
    m = 0
    for c in range(ncell):
        if rank[c]:
            rank[c] = m
            m += 1
    sums = np.zeros((m, 3), np.float32)
    counts = np.zeros(m, np.int64)
    for t in range(n):
        r = rank[flat[t]]
        counts[r] += 1
        for d in range(3):
            sums[r, d] += p[t, d]
    out = np.empty((m, 3), np.float32)
    for r in range(m):
        inv = np.float32(1.0 / counts[r])
        for d in range(3):
            out[r, d] = sums[r, d] * inv
    return out


def voxel_means(points: np.ndarray, origin: np.ndarray, voxel: np.float32) -> np.ndarray | None:
    """Grid subsampling kernel (see :func:`gmonet_jax.data.pyramid.grid_subsample`); None when too sparse."""
    p = np.ascontiguousarray(points, dtype=np.float32)
    out = _voxel_means(p, np.asarray(origin, np.float32), np.float32(voxel), 64 * len(p) + 4096)
    return out if len(out) else None
