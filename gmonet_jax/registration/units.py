"""Point-scale sanity checks for user scans (millimetres vs metres, a voxel that does not fit the data)."""

from __future__ import annotations

import math

import numpy as np

#: the robust statistics of a cloud (median, percentiles) are taken on at most this many of its points, evenly
#: strided through it: on a 2M-point scan they otherwise cost more than the network
STATISTICS_POINTS = 200_000


def statistics_sample(points: np.ndarray, limit: int = STATISTICS_POINTS) -> np.ndarray:
    """At most ``limit`` rows of ``points``, every k-th (a view; all of them when there are fewer): what the
    percentiles and medians of the checks below read."""
    return points[::-(-len(points) // limit)] if len(points) > limit else points


def robust_extent(points: np.ndarray) -> float:
    """Diagonal of the 1st-99th percentile bounding box (insensitive to a few stray points; on
    :func:`statistics_sample`)."""
    p = np.asarray(statistics_sample(points), dtype=np.float64)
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
        guess = " - the coordinates look like millimetres (scale them by 0.001)" if extent > 500 else ""
        msgs.append(f"{name}: extent {extent:.4g} is {cells:.0f} voxels of {voxel:g}{guess}")
    elif cells < 8:
        msgs.append(f"{name}: extent {extent:.4g} is only {cells:.1f} voxels of {voxel:g}; the voxel is too "
                    "large for this cloud (or its units are kilometres)")
    return msgs


def drop_far_outliers(points: np.ndarray, name: str, factor: float = 100.0) -> tuple[np.ndarray, str | None]:
    """Remove points farther from the cloud's median than ``factor`` x its 99th-percentile distance (a stray
    point at 1e30 would otherwise make every voxel grid and KD-tree degenerate); the median and the percentile
    are the :func:`statistics_sample`'s. Returns (kept points, message or None). The computation is float64, so
    huge finite coordinates do not overflow."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 10:
        return points, None
    sample = statistics_sample(p)
    centre = np.median(sample, axis=0)
    d = np.linalg.norm(p - centre, axis=1)
    scale = float(np.percentile(d if sample is p else np.linalg.norm(sample - centre, axis=1), 99))
    if not np.isfinite(d).all():
        keep = np.isfinite(d)
    elif scale <= 0:
        return points, None
    else:
        keep = d <= factor * scale
    if keep.all():
        return points, None
    far = int((~keep).sum())
    message = (f"{name}: dropped {far} of {len(p)} points farther than {factor:g}x the cloud's 99th-percentile "
               f"radius ({scale:.4g}) from its median (outliers; the farthest at {np.nanmax(d):.3g})")
    return np.asarray(points)[keep], message


def common_offset(*clouds: np.ndarray) -> np.ndarray:
    """A float64 point to subtract from every cloud before a float32 cast: the centre of the first cloud's
    bounding box. Georeferenced coordinates (e.g. UTM, 5e6 m) lose ~0.5 m of precision in float32; centred
    they keep it. Register ``p - offset`` and map the transform back with :func:`uncentre_transform`."""
    p = np.asarray(clouds[0], dtype=np.float64)
    return (p.min(axis=0) + p.max(axis=0)) / 2.0


def uncentre_transform(transform: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The transform in the original frame from one estimated on clouds centred by ``offset``:
    ref - o = R (src - o) + t  =>  ref = R src + (t + o - R o)."""
    t = np.asarray(transform, dtype=np.float64).copy()
    o = np.asarray(offset, dtype=np.float64)
    t[:3, 3] = t[:3, 3] + o - t[:3, :3] @ o
    return t
