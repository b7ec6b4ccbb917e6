"""The multi-scale point pyramid of one cloud and its padding budgets (host, numpy + SciPy cKDTree).

Per level l (paper Sec. III-B; GeoTransformer's KPConv-FPN input):

* points_0 = the input cloud; points_{l+1} = grid subsampling of points_l with voxel ``voxel_size * 2**(l+1)``
  (voxel barycenters);
* neighbors_l   = radius neighbours of points_l in points_l within r_l = base_radius * voxel_size * 2**l;
* subsampling_l = radius neighbours of points_{l+1} (queries) in points_l (support) within r_l;
* upsampling_l  = neighbours of points_l (queries) in points_{l+1} (support) within 2 r_l (column 0 = nearest).

Neighbour lists are sorted by distance, truncated to the neighbour limit, and padded with the shadow index
(= number of support points). Everything is vectorised: one cKDTree per level, ``query(k, distance_upper_bound)``
returns sorted, truncated neighbours with the support size as the missing index - exactly the shadow index.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.config import Config, DataConfig
from gmonet_jax.errors import InputError

MIN_POINTS = 4  # a cloud needs at least this many points (after dropping NaN rows) to build a pyramid


class CloudPyramid(NamedTuple):
    """Unpadded pyramid of one cloud; index arrays use the shadow index of the level they index into.

    points:      L arrays (n_l, 3) float32.
    neighbors:   L arrays (n_l, K_l) int32, shadow n_l.
    subsampling: L-1 arrays (n_{l+1}, K_l) int32, shadow n_l.
    upsampling:  L-1 arrays (n_l, K_up) int32, shadow n_{l+1}.
    """

    points: tuple[np.ndarray, ...]
    neighbors: tuple[np.ndarray, ...]
    subsampling: tuple[np.ndarray, ...]
    upsampling: tuple[np.ndarray, ...]

    @property
    def lengths(self) -> tuple[int, ...]:
        return tuple(len(p) for p in self.points)


try:  # optional compiled cell-list search (~5x less CPU than cKDTree on 3DMatch level 0)
    from gmonet_jax.data._grid_search import CellGrid as _CellGrid
    from gmonet_jax.data._grid_search import grid_radius_neighbors as _grid_radius_neighbors
    from gmonet_jax.data._grid_search import voxel_means as _voxel_means
except ImportError:  # pragma: no cover - numba missing: cKDTree only
    _grid_radius_neighbors = _CellGrid = _voxel_means = None


def grid_subsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-barycenter subsampling: (N, 3) -> (M, 3) float32, one point (the mean) per occupied voxel.

    Voxel of p = floor((p - origin) / v) with origin = floor(min / v) * v; the mean is a float32 sum in point
    order times float32(1 / count), as the reference computes it. Output sorted by voxel key.
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    # voxel keys in float32 arithmetic, as the reference C++ (coordinates are often mm-quantised and sit exactly
    # on voxel boundaries, where float32 vs float64 rounding changes the count: 5091 vs 5157 on redkitchen 0)
    p32 = np.asarray(points, np.float32)
    v = np.float32(voxel_size)
    origin = np.floor(p32.min(0) * (np.float32(1.0) / v)) * v
    if _voxel_means is not None:  # compiled dense-table reduction (same keys, same float64 sums)
        out = _voxel_means(p32, origin, v)
        if out is not None:
            return out
    keys = np.floor((p32 - origin) / v).astype(np.int64)  # (N, 3) >= 0
    keys = np.maximum(keys, 0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    m = len(counts)
    out = np.zeros((m, 3), np.float32)
    np.add.at(out, inverse.ravel(), p32)  # float32 sums in point order, as the reference's C++ (and the kernel)
    return out * (np.float32(1.0) / counts.astype(np.float64)).astype(np.float32)[:, None]


def radius_neighbors(queries: np.ndarray, support: np.ndarray | cKDTree, radius: float, limit: int,
                     sort: bool = True, backend: str = "auto", nearest_bound: float | None = None) -> np.ndarray:
    """(Nq, limit) int32: the ``limit`` nearest support points strictly within ``radius``; missing entries are
    ``len(support)`` (the shadow index). Column 0 is the nearest; the rest sorted by distance when ``sort``
    (otherwise any order - KPConv and max-pooling do not depend on it).

    backend: "grid" (numba cell list), "kdtree" (SciPy cKDTree, always sorted) or "auto" (grid when available).
    nearest_bound: with limit 1, a guaranteed bound on the nearest distance (speeds up the grid search).
    """
    if backend not in ("auto", "grid", "kdtree"):
        raise ValueError(f"unknown neighbour backend {backend!r}; choose 'auto', 'grid' or 'kdtree'")
    n = support.n if isinstance(support, cKDTree) else len(support)
    if len(queries) == 0 or limit == 0 or n == 0:
        return np.full((len(queries), limit), n, np.int32)
    if backend != "kdtree" and not isinstance(support, cKDTree):
        if _grid_radius_neighbors is None:
            if backend == "grid":
                raise ImportError("backend='grid' needs numba (pip install numba)")
        else:
            out = _grid_radius_neighbors(queries, support, radius, limit, sort=sort,
                                         nearest_bound=nearest_bound if limit == 1 else None)
            if out is not None:
                return out
    tree = support if isinstance(support, cKDTree) else cKDTree(np.asarray(support, np.float64))
    dist, idx = tree.query(np.asarray(queries, np.float64), k=limit, distance_upper_bound=radius, workers=-1)
    idx = idx.reshape(len(queries), limit)
    dist = dist.reshape(len(queries), limit)
    # cKDTree includes d == radius; the reference uses a strict test (d^2 < r^2)
    return np.where(dist < radius, idx, n).astype(np.int32)


def level_radii(cfg: DataConfig) -> tuple[float, ...]:
    """r_l = base_radius * voxel_size * 2**l."""
    return tuple(cfg.base_radius * cfg.voxel_size * 2**l for l in range(cfg.num_stages))


def nearest_bound(cfg: DataConfig, fine_level: int, coarse_level: int) -> float:
    """A bound on the distance from any level-``fine_level`` point to its nearest level-``coarse_level`` point.

    Level l+1 is the voxel-barycenter subsampling of level l, so a point's own voxel barycenter lies within the
    voxel diagonal sqrt(3) x voxel_{l+1}; chaining the levels adds those diagonals (1 % margin for float32).
    """
    if not 0 <= fine_level < coarse_level < cfg.num_stages:
        raise ValueError(f"need 0 <= fine_level < coarse_level < num_stages, got {fine_level}, {coarse_level}")
    return 1.01 * math.sqrt(3.0) * sum(cfg.voxel_size * 2**l for l in range(fine_level + 1, coarse_level + 1))


def _check_limits(cfg: DataConfig) -> tuple[int, ...]:
    lim = tuple(int(x) for x in cfg.neighbor_limits)
    if len(lim) != cfg.num_stages:  # the commands and the network's describer calibrate empty limits first
        raise InputError(
            f"data.neighbor_limits has {len(lim)} entries for data.num_stages = {cfg.num_stages}: give one "
            "neighbour limit per stage (a preset's or a checkpoint's, or --set data.neighbor_limits=N,N,... where "
            "a command takes --set), or leave them empty where the data calibrates them")
    if min(lim) < 1:
        raise InputError(f"data.neighbor_limits must be >= 1, got {lim}")
    return lim


def build_pyramid(points: np.ndarray, cfg: DataConfig, name: str = "cloud", sort: bool = False,
                  backend: str = "auto") -> CloudPyramid:
    """The pyramid of one cloud (module docstring). points: (N, 3) float32, N >= MIN_POINTS.

    sort: neighbour columns sorted by distance (the reference order); by default only column 0 (the nearest,
    the query itself for ``neighbors``) is guaranteed - the model does not depend on the rest of the order.
    """
    limits = _check_limits(cfg)
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3) points, got shape {pts.shape}")
    if len(pts) < MIN_POINTS:
        raise ValueError(f"{name}: {len(pts)} points; a pyramid needs at least {MIN_POINTS}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name}: NaN/Inf coordinates (sources drop them; check the augmentation/transform)")
    radii = level_radii(cfg)
    levels = [pts]
    for l in range(1, cfg.num_stages):
        levels.append(grid_subsample(levels[-1], cfg.voxel_size * 2**l))
    neighbors, sub, up = [], [], []
    kw = {"sort": sort, "backend": backend}
    use_grid = backend != "kdtree" and _CellGrid is not None
    for l in range(cfg.num_stages):
        last = l + 1 == cfg.num_stages
        # one cell list of level l (cell = r_l) serves both its own neighbours and the subsampling queries
        grid = _CellGrid(levels[l], radii[l]) if use_grid and _CellGrid.fits(levels[l], radii[l]) else None
        if grid is not None:
            neighbors.append(grid.query(levels[l], radii[l], limits[l], sort=sort))
            if not last:
                sub.append(grid.query(levels[l + 1], radii[l], limits[l], sort=sort))
        else:
            neighbors.append(radius_neighbors(levels[l], levels[l], radii[l], limits[l], **kw))
            if not last:
                sub.append(radius_neighbors(levels[l + 1], levels[l], radii[l], limits[l], **kw))
        if not last:
            up.append(radius_neighbors(levels[l], levels[l + 1], 2 * radii[l], cfg.upsampling_limit,
                                       nearest_bound=nearest_bound(cfg, l, l + 1), **kw))
    return CloudPyramid(tuple(levels), tuple(neighbors), tuple(sub), tuple(up))


def calibrate_neighbor_limits(samples: Iterable, cfg: DataConfig, quantile: float = 0.8,
                              max_samples: int = 100) -> tuple[int, ...]:
    """Per-level neighbour limits: the ``quantile`` (80%, as the reference) of radius-neighbour counts over the
    points of both clouds of up to ``max_samples`` pairs (PairSamples or (src, ref) tuples)."""
    radii = level_radii(cfg)
    counts: list[list[np.ndarray]] = [[] for _ in range(cfg.num_stages)]
    for k, s in enumerate(samples):
        if k >= max_samples:
            break
        for cloud in (s[0], s[1]):
            pts = np.asarray(cloud, np.float32)
            if len(pts) > cfg.point_limit:
                pts = pts[np.random.default_rng(k).permutation(len(pts))[: cfg.point_limit]]
            for l in range(cfg.num_stages):
                if l:
                    pts = grid_subsample(pts, cfg.voxel_size * 2**l)
                tree = cKDTree(pts.astype(np.float64))
                counts[l].append(np.asarray(tree.query_ball_point(pts, radii[l], return_length=True)))
    if not counts[0]:
        raise ValueError("calibrate_neighbor_limits: no samples given")
    return tuple(int(math.ceil(np.quantile(np.concatenate(c), quantile))) for c in counts)


# ----------------------------------------------------------------------------------------------------------
# padding budgets


def _round_up(x: float, multiple: int) -> int:
    return max(multiple, int(math.ceil(x / multiple)) * multiple)


def budget_ladder(cfg: DataConfig) -> tuple[tuple[int, ...], ...]:
    """The size classes (each: one point budget per level), ascending; the last class always fits.

    ``cfg.budget_ladder`` when given (validated); otherwise for each step s in ``budget_steps`` the class
    round_up(point_limit * s * budget_ratios[l]), then a safe class point_limit * 2**-l and the catch-all
    (point_limit,) * L (no level can exceed the level-0 count, which point_limit caps).
    """
    L, P, m = cfg.num_stages, cfg.point_limit, cfg.budget_multiple
    if cfg.budget_ladder:
        ladder = tuple(tuple(int(b) for b in c) for c in cfg.budget_ladder)
        for c in ladder:
            if len(c) != L:
                raise ValueError(f"DataConfig.budget_ladder class {c} has {len(c)} budgets, need {L} (one per level)")
        return tuple(sorted(set(ladder), key=_class_cost))
    if len(cfg.budget_ratios) < L:
        raise ValueError(f"DataConfig.budget_ratios has {len(cfg.budget_ratios)} entries, need {L}")
    classes = {tuple(_round_up(P * s * cfg.budget_ratios[l], m) for l in range(L)) for s in cfg.budget_steps}
    classes.add(tuple(_round_up(P * 2.0**-l, m) for l in range(L)))
    classes.add((_round_up(P, m),) * L)
    return tuple(sorted(classes, key=_class_cost))


def _class_cost(c: Sequence[int]) -> tuple[int, tuple[int, ...]]:
    # ascending total points (ties: lexicographic), so the first class that fits is the cheapest
    return (sum(c), tuple(c))


def choose_budget(counts: Sequence[Sequence[int]], ladder: Sequence[Sequence[int]]) -> tuple[int, ...]:
    """First class (ladder order: ascending total size) with budget >= count at every level for every cloud.

    counts: per cloud, the per-level real point counts. Raises ValueError when none fits.
    """
    need = np.max(np.asarray(counts), axis=0)
    for c in ladder:
        if all(b >= n for b, n in zip(c, need, strict=True)):
            return tuple(c)
    raise ValueError(f"no budget class fits per-level counts {need.tolist()}; largest class is {tuple(ladder[-1])} "
                     "(raise DataConfig.point_limit or extend DataConfig.budget_ladder)")


def pad_rows(x: np.ndarray, rows: int, value) -> np.ndarray:
    """Pad axis 0 of ``x`` to ``rows`` with ``value``."""
    if len(x) > rows:
        raise ValueError(f"array with {len(x)} rows does not fit the budget {rows}")
    out = np.full((rows,) + x.shape[1:], value, dtype=x.dtype)
    out[: len(x)] = x
    return out


def level_counts(points: np.ndarray, cfg: DataConfig) -> tuple[int, ...]:
    """Per-level point counts of the pyramid of ``points`` (grid subsampling chain only; cheap)."""
    counts, pts = [len(points)], np.asarray(points, np.float32)
    for l in range(1, cfg.num_stages):
        pts = grid_subsample(pts, cfg.voxel_size * 2**l)
        counts.append(len(pts))
    return tuple(counts)


def ladder_from_counts(need: np.ndarray, cfg: DataConfig, num_classes: int = 4,
                       margin: float = 1.1) -> tuple[tuple[int, ...], ...]:
    """Size classes from observed per-pair needs (S, L) (max over the two clouds of each pair).

    Pairs are ordered by total need and cut at ``num_classes`` quantiles; class k budgets every level at
    ``margin`` x the largest need among pairs up to cut k (so classes grow monotonically), rounded up to
    ``cfg.budget_multiple``. The safe and catch-all classes of :func:`budget_ladder` are appended, so any pair
    still fits; at most num_classes + 2 shapes.
    """
    need = np.asarray(need, np.int64).reshape(-1, cfg.num_stages)
    if len(need) == 0:
        raise ValueError("ladder_from_counts: no counts")
    if not 1 <= num_classes <= 6:
        raise ValueError(f"num_classes must be in [1, 6] (<= 8 shapes with the 2 fallback classes), got {num_classes}")
    need = need[np.argsort(need.sum(1), kind="stable")]
    m, P, L = cfg.budget_multiple, cfg.point_limit, cfg.num_stages
    cuts = sorted({int(math.ceil(len(need) * (k + 1) / num_classes)) for k in range(num_classes)})
    classes = set()
    for c in cuts:
        top = need[:c].max(0)
        classes.add(tuple(min(_round_up(margin * top[l], m), _round_up(P, m)) for l in range(L)))
    classes.add(tuple(_round_up(P * 2.0**-l, m) for l in range(L)))
    classes.add((_round_up(P, m),) * L)
    return tuple(sorted(classes, key=_class_cost))


def with_calibrated_limits(cfg: Config, source, num_pairs: int, log=print) -> Config:
    """``cfg`` with empty ``data.neighbor_limits`` filled from the first ``num_pairs`` pairs of ``source`` (80th
    percentile, :func:`calibrate_neighbor_limits`); ``cfg`` itself when the limits are set."""
    if cfg.data.neighbor_limits:
        return cfg
    n = max(1, min(num_pairs, len(source)))
    limits = calibrate_neighbor_limits((source[i] for i in range(n)), cfg.data)
    log(f"[data] neighbour limits calibrated on {n} training pairs (80th percentile): {list(limits)}")
    return cfg.replace(data=cfg.data.replace(neighbor_limits=limits))
