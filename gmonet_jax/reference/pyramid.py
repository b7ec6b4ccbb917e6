"""The reference's stack-mode pyramid in our terms, and ours against it.

The reference stacks the two clouds: ``points_i`` (ref rows then src rows), ``lengths_i`` ``[n_ref, n_src]``,
``neighbors_i``, ``subsampling_i``, ``upsampling_i`` (indices into the stacked level they point at; shadow = the
stacked count). :func:`batch_from_stacked` turns that into our per-cloud padded ``Batch`` (labels left empty),
:func:`network_batch` strips a batch to what the network reads, :func:`stacked_rows` goes back to the stacked row
order, and :func:`compare_pyramid` compares our own pyramid with the reference's as point sets and row sets."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.data.batch import Batch
from gmonet_jax.data.loader import repad_batch
from gmonet_jax.errors import InputError

__all__ = ["batch_from_stacked", "compare_pyramid", "network_batch", "row_permutation", "stacked_rows"]


def batch_from_stacked(inputs: Mapping[str, np.ndarray], num_stages: int, transform: np.ndarray | None = None):
    """The reference's stacked pyramid -> our ``Batch`` (one pair, no budget padding beyond the larger cloud).

    ``inputs``: ``points_i`` (N_i, 3) ref rows then src rows, ``lengths_i`` [n_ref, n_src], ``neighbors_i``,
    ``subsampling_i``, ``upsampling_i`` (indices into the stacked level they point at; shadow = its row count).
    Label fields are empty (zeros / no correspondences)."""

    lengths = np.stack([np.asarray(inputs[f"lengths_{i}"], np.int64) for i in range(num_stages)], axis=1)  # (2, L)
    budgets = lengths.max(axis=0)

    def split_points(i):
        p = np.asarray(inputs[f"points_{i}"], np.float32)
        n0, n1 = lengths[:, i]
        out = np.zeros((2, budgets[i], 3), np.float32)
        out[0, :n0], out[1, :n1] = p[:n0], p[n0:n0 + n1]
        return out

    def split_index(name, rows_level, into_level):
        idx = np.asarray(inputs[name], np.int64)
        r0, r1 = lengths[:, rows_level]
        i0, i1 = lengths[:, into_level]
        total = i0 + i1
        out = np.zeros((2, budgets[rows_level], idx.shape[1]), np.int32)
        for c, (rows, offset, n_into) in enumerate(((slice(0, r0), 0, i0), (slice(r0, r0 + r1), i0, i1))):
            block = idx[rows]
            local = block - offset
            bad = (block < total) & ((local < 0) | (local >= n_into))
            if bad.any():
                raise InputError(f"{name}: rows of cloud {c} index the other cloud's points")
            local = np.where(block >= total, n_into, local)
            out[c, : len(block)] = local
            out[c, len(block):] = n_into
        return out

    pts = tuple(split_points(i) for i in range(num_stages))
    nbs = tuple(split_index(f"neighbors_{i}", i, i) for i in range(num_stages))
    sub = tuple(split_index(f"subsampling_{i}", i + 1, i) for i in range(num_stages - 1))
    up = tuple(split_index(f"upsampling_{i}", i, i + 1) for i in range(num_stages - 1))
    nc, nf = budgets[-1], budgets[min(1, num_stages - 1)]
    t = np.eye(4, dtype=np.float32) if transform is None else np.asarray(transform, np.float32)
    return Batch(points=pts, lengths=lengths.astype(np.int32), neighbors=nbs, subsampling=sub, upsampling=up,
                 transform=t, fine_overlap=np.zeros((2, nf), np.float32), patches=np.zeros((2, nc, 1), np.int32),
                 patch_overlap=np.zeros((nc, nc), np.float32), corr=np.zeros((1, 2), np.int32),
                 corr_mask=np.zeros((1,), bool))


def network_batch(batch: Batch, fine_level: int, like: Batch | None = None) -> Batch:
    """``batch`` with only what the network reads: labels emptied (zeros, shadow indices, no correspondences) and
    the upsampling cut to its nearest column (the decoder reads column 0 alone). With ``like``, re-padded to its
    level budgets when they hold the pair, so that one compiled network serves both batches (the reference's
    stacked pyramid comes unpadded, 36-40 upsampling columns wide; the pipeline's is padded to its size classes).
    """
    L = batch.num_levels
    nc, nf = batch.points[L - 1].shape[1], batch.points[fine_level].shape[1]
    shadow = np.asarray(batch.lengths, np.int32)[:, fine_level]
    lean = batch._replace(
        upsampling=tuple(np.ascontiguousarray(u[:, :, :1]) for u in batch.upsampling),
        fine_overlap=np.zeros((2, nf), np.float32),
        patches=np.broadcast_to(shadow[:, None, None], (2, nc, 1)).astype(np.int32),
        patch_overlap=np.zeros((nc, nc), np.float32), corr=shadow[None].copy(), corr_mask=np.zeros((1,), bool))
    if like is None:
        return lean
    budget = tuple(p.shape[1] for p in like.points) + (like.points[-1].shape[1], 1)
    try:
        return repad_batch(lean, budget, fine_level)
    except ValueError:  # the other pyramid's budget cannot hold this one: a second compile, same numbers
        return lean


def stacked_rows(x: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Our (2, N, ...) per-cloud rows -> the reference's stacked (n_ref + n_src, ...) order."""
    x = np.asarray(x)
    return np.concatenate([x[0, : lengths[0]], x[1, : lengths[1]]], axis=0)


def row_permutation(ours: np.ndarray, ref: np.ndarray, tol: float = 1e-5) -> tuple[np.ndarray, float]:
    """For each reference row its row in ``ours`` (the same points in another order) and the largest
    distance between matched points. Raises InputError when the point sets differ (not a bijection within
    ``tol``)."""

    if len(ours) != len(ref):
        raise InputError(f"{len(ours)} points vs the reference's {len(ref)}")
    dist, idx = cKDTree(np.asarray(ours, np.float64)).query(np.asarray(ref, np.float64))
    worst = float(dist.max()) if len(dist) else 0.0
    if worst > tol or len(np.unique(idx)) != len(idx):
        raise InputError(f"point sets differ (largest nearest distance {worst:.3g}, {len(idx) - len(np.unique(idx))} "
                         "duplicates)")
    return idx, worst


def _row_sets_equal(ours_rows, ref_rows, q_pts, s_pts, n_ours, n_ref) -> tuple[int, int, int]:
    """(equal rows, rows that differ only in points tied at the row's cut-off distance, other rows)."""
    equal = tied = other = 0
    for i, (a, b) in enumerate(zip(ours_rows, ref_rows, strict=True)):
        sa, sb = set(a[a < n_ours].tolist()), set(b[b < n_ref].tolist())
        if sa == sb:
            equal += 1
            continue
        da = {j: float(np.linalg.norm(s_pts[j] - q_pts[i])) for j in sa}
        db = {j: float(np.linalg.norm(s_pts[j] - q_pts[i])) for j in sb}
        cut = min(max(da.values(), default=0.0), max(db.values(), default=0.0))
        below_a = {j for j, dj in da.items() if dj < cut - 1e-6}
        below_b = {j for j, dj in db.items() if dj < cut - 1e-6}
        if below_a == below_b:
            tied += 1
        else:
            other += 1
    return equal, tied, other


def compare_pyramid(batch, inputs: Mapping[str, np.ndarray], num_stages: int) -> tuple[dict, list[list[np.ndarray]]]:
    """Our pyramid (``batch``) against the reference's stacked one: per level and cloud the point-set match
    (``max_point_error`` in metres, ``max_point_error_rel`` relative to the largest coordinate: float32
    barycenters summed in another order differ by an ulp) and the neighbour / subsampling / upsampling rows
    compared as sets (in reference indices).
    Returns (report, perms) with perms[l][c] = our row of each reference row."""
    ref = batch_from_stacked(inputs, num_stages)
    report: dict[str, Any] = {"levels": []}
    perms: list[list[np.ndarray]] = []
    for lvl in range(num_stages):
        row = {"level": lvl, "points": [], "max_point_error": 0.0}
        perms.append([])
        for c in range(2):
            n_ours, n_ref = int(batch.lengths[c, lvl]), int(ref.lengths[c, lvl])
            if n_ours != n_ref:
                raise InputError(f"level {lvl} cloud {c}: {n_ours} points, the reference has {n_ref}")
            # float32 barycenters summed in another order differ by an ulp of the coordinates (~8e-6 at 80 m)
            scale = max(1.0, float(np.abs(ref.points[lvl][c, :n_ref]).max(initial=0.0)))
            perm, worst = row_permutation(batch.points[lvl][c, :n_ours], ref.points[lvl][c, :n_ref], tol=1e-5 * scale)
            perms[lvl].append(perm)
            row["points"].append(n_ref)
            row["max_point_error"] = max(row["max_point_error"], worst)
            row["max_point_error_rel"] = max(row.get("max_point_error_rel", 0.0), worst / scale)
        report["levels"].append(row)
    inverse = [[np.argsort(p) for p in lv] for lv in perms]  # our row -> reference row

    def to_ref(idx, into, c):
        n = int(ref.lengths[c, into])
        inv = inverse[into][c]
        return np.where(idx < n, inv[np.minimum(idx, n - 1)], n)

    for kind, pairs in (("neighbors", [(l, l) for l in range(num_stages)]),
                        ("subsampling", [(l + 1, l) for l in range(num_stages - 1)]),
                        ("upsampling", [(l, l + 1) for l in range(num_stages - 1)])):
        for k, (rows, into) in enumerate(pairs):
            ours_arr, ref_arr = getattr(batch, kind)[k], getattr(ref, kind)[k]
            tot = {"equal": 0, "tied": 0, "other": 0}
            for c in range(2):
                n_rows, n_into = int(ref.lengths[c, rows]), int(ref.lengths[c, into])
                ours_rows = to_ref(ours_arr[c, :n_rows][perms[rows][c]], into, c)
                if kind == "upsampling":  # only column 0 (the nearest) is used by the network
                    a, b = ours_rows[:, 0], ref_arr[c, :n_rows, 0]
                    q, sp = ref.points[rows][c, :n_rows], ref.points[into][c]
                    da = np.linalg.norm(sp[np.minimum(a, n_into - 1)] - q, axis=1)
                    db = np.linalg.norm(sp[np.minimum(b, n_into - 1)] - q, axis=1)
                    eq = a == b
                    tie = ~eq & (np.abs(da - db) < 1e-6)
                    tot["equal"] += int(eq.sum())
                    tot["tied"] += int(tie.sum())
                    tot["other"] += int((~eq & ~tie).sum())
                    continue
                e, t, o = _row_sets_equal(ours_rows, ref_arr[c, :n_rows], ref.points[rows][c],
                                          ref.points[into][c], n_into, n_into)
                tot["equal"] += e
                tot["tied"] += t
                tot["other"] += o
            report["levels"][rows].setdefault(kind, tot)
    return report, perms
