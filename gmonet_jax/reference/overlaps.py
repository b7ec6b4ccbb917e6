"""The ground-truth superpoint-patch overlaps (the coarse labels) against the reference's list.

The reference decides which superpoint patches overlap in float32 with its own distance formula;
:func:`patch_overlaps_reference_arithmetic` reproduces that arithmetic (an oracle: on the reference's own points it
must give exactly its list) and :func:`compare_gt_node_corr` checks our exact-distance labels against the list,
explaining every differing pair by a float32 tie of the reference's arithmetic."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.geometry import apply_transform

__all__ = ["compare_gt_node_corr", "patch_overlaps_reference_arithmetic"]


def _tie_nodes(batch, fine_level: int, radius: float, tol: float = 1e-4) -> list[set[int]]:
    """Per cloud, our superpoints whose patch holds a fine point at a float32 tie of the GT patch overlap: a
    point about equally near two superpoints, or a point whose distance to a point of the other cloud (GT
    transform applied) is within ``tol`` of ``radius``. The reference decides both with float32
    |a|^2 - 2ab + |b|^2 on coordinates of a few metres, whose rounding (~1e-6 m^2) moves a distance near 5 cm
    by up to ~5e-5 m: ``tol`` = 1e-4 m covers it."""


    lengths, cl = np.asarray(batch.lengths), len(batch.points) - 1
    fine = [np.asarray(batch.points[fine_level][c, : lengths[c, fine_level]], np.float64) for c in range(2)]
    nodes = [np.asarray(batch.points[cl][c, : lengths[c, cl]], np.float64) for c in range(2)]
    fine[1] = apply_transform(fine[1], np.asarray(batch.transform, np.float64))
    nodes_moved = [nodes[0], apply_transform(nodes[1], np.asarray(batch.transform, np.float64))]
    out = []
    for c in range(2):
        d, i = cKDTree(nodes_moved[c]).query(fine[c], k=2)
        tied = set(i[d[:, 1] - d[:, 0] < tol].ravel().tolist())
        other = cKDTree(fine[1 - c])
        near = other.query_ball_point(fine[c], radius + tol)
        for p, cand in enumerate(near):
            if cand and np.any(np.abs(np.linalg.norm(fine[1 - c][cand] - fine[c][p], axis=1) - radius) < tol):
                tied.add(int(i[p, 0]))
        out.append(tied)
    return out


def compare_gt_node_corr(batch, perms: list[list[np.ndarray]], taps: Mapping[str, np.ndarray], fine_level: int,
                  radius: float, patch_k: int, reference_points) -> dict[str, Any]:
    """Our GT superpoint-patch overlaps against the reference's list, in reference superpoint indices.

    Checks: (1) the definition - the reference's float32 arithmetic
    (:func:`patch_overlaps_reference_arithmetic`) on its own pyramid (``reference_points[level][cloud]``) gives
    exactly its list (pairs as a set, overlaps to 1e-6); (2) our labels (``batch.patch_overlap``, exact
    distances, our pyramid) contain every reference pair and differ only in pairs that involve a superpoint at a
    float32 tie (:func:`_tie_nodes`), which the reference decides by rounding."""
    cl = len(batch.points) - 1
    perm_c = perms[cl]
    po = np.asarray(batch.patch_overlap)
    n0, n1 = len(perm_c[0]), len(perm_c[1])
    ours = po[:n0, :n1][np.ix_(perm_c[0], perm_c[1])]  # reference superpoint order
    ref_idx, ref_ov = taps["out.gt_node_corr_indices"], taps["out.gt_node_corr_overlaps"]
    ref_value = {tuple(p): float(v) for p, v in zip(ref_idx.tolist(), ref_ov, strict=True)}
    a = set(map(tuple, np.argwhere(ours > 0).tolist()))
    differing = sorted((a ^ set(ref_value)) | {p for p in a & set(ref_value) if abs(ours[p] - ref_value[p]) > 1e-6})
    ties = _tie_nodes(batch, fine_level, radius)
    inv = [np.argsort(perm_c[c]) for c in range(2)]  # our superpoint -> reference superpoint
    ties_ref = [{int(inv[c][t]) for t in ties[c]} for c in range(2)]
    unexplained = [p for p in differing if p[0] not in ties_ref[0] and p[1] not in ties_ref[1]]
    common = a & set(ref_value)
    err = max((abs(float(ours[p]) - ref_value[p]) for p in common), default=0.0)
    # the definition: the reference's own float32 arithmetic on its own pyramid must give exactly its list;
    # on ours (equal up to an ulp) it is reported (an ulp can flip a point equidistant from two superpoints)
    lengths = np.asarray(batch.lengths)
    pf, pc = perms[fine_level], perms[cl]
    ours_pyr = ([np.asarray(batch.points[fine_level][c, : lengths[c, fine_level]])[pf[c]] for c in range(2)],
                [np.asarray(batch.points[cl][c, : lengths[c, cl]])[pc[c]] for c in range(2)])
    ref_pyr = ([np.asarray(reference_points[fine_level][c]) for c in range(2)],
               [np.asarray(reference_points[cl][c]) for c in range(2)])

    def oracle_vs_reference(fine, nodes):
        o = patch_overlaps_reference_arithmetic(fine, nodes, np.asarray(batch.transform), patch_k, radius)
        common_o = set(o) & set(ref_value)
        e = max((abs(o[p] - ref_value[p]) for p in common_o), default=0.0)
        return {"pairs": len(o), "common": len(common_o), "max_overlap_error": e,
                "ok": set(o) == set(ref_value) and e <= 1e-6}

    definition = oracle_vs_reference(*ref_pyr)
    return {"ours": len(a), "reference": len(ref_value), "common": len(common), "differing": len(differing),
            "differing_at_ties": len(differing) - len(unexplained), "max_overlap_error": err,
            "tie_superpoints": [len(t) for t in ties], "reference_arithmetic": definition,
            "reference_arithmetic_on_our_pyramid": oracle_vs_reference(*ours_pyr),
            "ok": definition["ok"] and len(common) == len(ref_value) and not unexplained}


def _sq_expansion(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The reference's float32 squared distances |a|^2 - 2 a.b + |b|^2, clamped at 0: (..., N, 3), (..., M, 3)."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    sq = (a * a).sum(-1)[..., :, None] - 2.0 * (a @ np.swapaxes(b, -1, -2)) + (b * b).sum(-1)[..., None, :]
    return np.maximum(sq, np.float32(0.0))


def patch_overlaps_reference_arithmetic(fine: list[np.ndarray], nodes: list[np.ndarray], transform: np.ndarray,
                                        patch_k: int, radius: float) -> dict[tuple[int, int], float]:
    """GT superpoint-patch overlaps computed the way the reference computes them, in float32 with its distance
    formula: each fine point to its nearest superpoint, patches of the ``patch_k`` nearest assigned points,
    pairs whose enclosing spheres (+ radius) intersect, overlap = mean of the two patches' fractions of points with
    a partner closer than ``radius``. ``fine`` / ``nodes``: per cloud (ref, src), src in its own frame. An oracle
    for :func:`compare_gt_node_corr`: on the reference's own points it must reproduce its list."""
    t = np.asarray(transform, np.float32)
    fine = [np.asarray(fine[0], np.float32), np.asarray(fine[1], np.float32) @ t[:3, :3].T + t[:3, 3]]
    nodes = [np.asarray(nodes[0], np.float32), np.asarray(nodes[1], np.float32) @ t[:3, :3].T + t[:3, 3]]
    patches, masks, max_d = [], [], []
    for f, n in zip(fine, nodes, strict=True):
        sq = _sq_expansion(n, f)  # (M, N)
        owner = np.argmin(sq, axis=0)  # (N,) first index among equal values, as torch
        masked = np.where(owner[None, :] == np.arange(len(n))[:, None], sq, np.float32(1e12))
        k = min(patch_k, f.shape[0])
        idx = np.argsort(masked, axis=1, kind="stable")[:, :k]  # (M, k)
        mask = owner[idx] == np.arange(len(n))[:, None]
        d = np.linalg.norm(f[idx] - n[:, None, :], axis=-1)
        patches.append(f[idx])
        masks.append(mask)
        max_d.append(np.where(mask, d, 0.0).max(axis=1))
    centre = np.sqrt(_sq_expansion(nodes[0], nodes[1]))
    cand = np.argwhere(max_d[0][:, None] + max_d[1][None, :] + np.float32(radius) - centre > 0)
    out = {}
    r2 = np.float32(radius) ** 2
    for i, j in cand:
        d = _sq_expansion(patches[0][i], patches[1][j])
        both = masks[0][i][:, None] & masks[1][j][None, :]
        hit = (d < r2) & both
        n0, n1 = masks[0][i].sum(), masks[1][j].sum()
        if n0 == 0 or n1 == 0:  # an empty patch: the reference's 0 / 0 is NaN, never > 0
            continue
        ov = 0.5 * (hit.any(1).sum() / n0 + hit.any(0).sum() / n1)
        if ov > 0:
            out[(int(i), int(j))] = float(ov)
    return out
