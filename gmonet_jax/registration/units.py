"""Point-scale sanity checks for user scans (millimetres vs metres, a voxel that does not fit the data)."""

from __future__ import annotations

import math

import numpy as np


def robust_extent(points: np.ndarray) -> float:
    """Diagonal of the 1st-99th percentile bounding box (insensitive to a few stray points)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return 0.0
    lo, hi = np.percentile(p, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


def scale_mismatch(src: np.ndarray, ref: np.ndarray, tolerance: float = 5.0) -> float | None:
    """Power-of-ten factor to multiply ``src`` by so its extent matches ``ref``'s, or None when the extents are
    within ``tolerance`` of each other (rigid registration cannot fix a scale difference)."""
    es, er = robust_extent(src), robust_extent(ref)
    if es <= 0 or er <= 0:
        return None
    ratio = es / er
    if 1.0 / tolerance <= ratio <= tolerance:
        return None
    return 10.0 ** (-round(math.log10(ratio)))


def voxel_problems(points: np.ndarray, voxel: float, name: str) -> list[str]:
    """Messages when ``voxel`` is implausible for the cloud's extent (e.g. millimetre data with a 2.5 cm voxel)."""
    extent = robust_extent(points)
    msgs = []
    if extent <= 0:
        return [f"{name}: all points coincide (extent 0)"]
    cells = extent / voxel
    if cells > 20000:
        guess = " - the coordinates look like millimetres (try --src-scale/--ref-scale 0.001)" if extent > 500 else ""
        msgs.append(f"{name}: extent {extent:.4g} is {cells:.0f} voxels of {voxel:g}{guess}")
    elif cells < 8:
        msgs.append(f"{name}: extent {extent:.4g} is only {cells:.1f} voxels of {voxel:g}; the voxel is too "
                    "large for this cloud (or its units are kilometres)")
    return msgs
