"""A hand-held scanning path through a room (:func:`scan_path`): the camera walks slowly through the free floor
space (:func:`free_space`), its view turns slowly from one part of the room to the next, with pitch / roll jitter.

Real 3DMatch fragments are 50 consecutive frames of a slow hand-held scan, so consecutive fragments are a few
degrees and a few decimetres apart (5-9 degrees, 0.2-0.4 m in the 7-scenes kitchen) and the pairs of 3DMatch
overlap are mostly a few fragments apart along the path, with loop closures now and then. The path here bounds
both per fragment spacing: ``step_m`` of camera travel and ``step_deg`` of rotation between any two samples
``samples_per_fragment`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from gmonet_jax.data.synthetic.mesh import RayCaster
from gmonet_jax.data.synthetic.render import camera_pose
from gmonet_jax.data.synthetic.scene import Scene

_CELL = 0.05  # free-space grid (m)
_SIGHT_MAX = 4.5  # how far the 2-D sight lines of the view score reach (m)
_YAWS = 36  # candidate view directions, 10 degrees apart
_SHARE_YAW = 0.75  # share of step_deg for the heading; the rest is pitch + roll jitter


@dataclass(frozen=True)
class FreeSpace:
    """The floor of a room on a grid: what stands on it and how far each cell is from it.

    origin (2,) xy of the centre of cell (0, 0); cell (2,) cell size in x and y (m); occupied (NX, NY) bool:
    something other than the floor is below the ceiling there; clearance (NX, NY) float64: distance (m) from
    the cell centre to the nearest occupied cell or the room's outer walls.
    """

    origin: np.ndarray
    cell: np.ndarray
    occupied: np.ndarray
    clearance: np.ndarray

    def index(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) xy -> (..., 2) int64 nearest cell, clipped to the grid."""
        ij = np.rint((np.asarray(xy, np.float64) - self.origin) / self.cell).astype(np.int64)
        return np.clip(ij, 0, np.array(self.occupied.shape) - 1)

    def centre(self, ij: np.ndarray) -> np.ndarray:
        """(..., 2) cell indices -> (..., 2) xy of their centres."""
        return self.origin + np.asarray(ij, np.float64) * self.cell

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) xy -> (...,) clearance (m), bilinear between cell centres (the field is 1-Lipschitz, so
        this is within half a cell of the distance to the nearest occupied cell)."""
        xy = np.asarray(xy, np.float64)
        g = ((xy - self.origin) / self.cell).reshape(-1, 2)
        return ndimage.map_coordinates(self.clearance, g.T, order=1, mode="nearest").reshape(xy.shape[:-1])


def free_space(scene: Scene, cell: float = _CELL) -> FreeSpace:
    """:class:`FreeSpace` of ``scene`` by casting one ray per grid cell straight down from 1 cm below the ceiling:
    a cell is free when the first thing its ray hits is the floor (object 0 of :func:`build_scene`). A ray that
    starts inside a solid hits the floor first, so solids must stop short of that (the "varied" rooms' columns
    and wall blocks stop 2 cm below the ceiling)."""
    sx, sy, sz = (float(v) for v in scene.size)
    nx, ny = max(2, int(round(sx / cell))), max(2, int(round(sy / cell)))
    step = np.array([sx / nx, sy / ny])
    origin = np.array([-sx / 2, -sy / 2]) + step / 2
    ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
    xy = origin + ij * step
    rays = np.concatenate([xy, np.full((len(xy), 1), sz - 0.01), np.tile([0.0, 0.0, -1.0], (len(xy), 1))], 1)
    hit = RayCaster(scene.vertices, scene.faces).cast(rays.astype(np.float32))
    finite = np.isfinite(hit["t_hit"])
    obj = np.full(len(xy), -1, np.int64)
    obj[finite] = scene.face_object[hit["primitive_ids"][finite].astype(np.int64)]
    occupied = (obj != 0).reshape(nx, ny)
    padded = np.pad(occupied, 1, constant_values=True)  # the outer walls just beyond the grid
    clearance = ndimage.distance_transform_edt(~padded, sampling=step)[1:-1, 1:-1]
    return FreeSpace(origin, step, occupied, clearance)


def walkable(free: FreeSpace, clearance: float) -> tuple[np.ndarray, float, float]:
    """(NX, NY) bool cells the path may be planned through, the planning clearance and the guaranteed one.

    Planned through the largest connected region at ``clearance + 0.1`` m from anything (the path is smoothed
    after planning, and cuts a corner by less than that); in a room without that much room the planning
    clearance shrinks to 3/4 of the largest clearance there is, and the guarantee to 0.1 m less than it.
    """
    top = float(free.clearance.max())
    plan = min(clearance + 0.1, 0.75 * top)
    guard = min(clearance, plan - 0.1)
    labels, n = ndimage.label(free.clearance >= plan, structure=np.ones((3, 3)))
    if n == 0:  # a degenerate grid: the single most open cell
        mask = np.zeros_like(free.occupied)
        mask[np.unravel_index(np.argmax(free.clearance), mask.shape)] = True
        return mask, plan, min(guard, top)
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes)), plan, guard


def _grid_graph(free: FreeSpace, mask: np.ndarray, guard: float) -> tuple[csr_matrix, np.ndarray]:
    """8-connected graph over the cells of ``mask``: (C, C) edge lengths weighted up near obstacles (the path
    keeps to open floor) and (C, 2) the cell index of each node."""
    cells = np.argwhere(mask)
    node = np.full(mask.shape, -1, np.int64)
    node[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    rows, cols, weights = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        nb = cells + (di, dj)
        ok = (nb[:, 0] >= 0) & (nb[:, 0] < mask.shape[0]) & (nb[:, 1] >= 0) & (nb[:, 1] < mask.shape[1])
        ok[ok] = node[nb[ok, 0], nb[ok, 1]] >= 0
        a, b = np.arange(len(cells))[ok], node[nb[ok, 0], nb[ok, 1]]
        length = float(np.hypot(di * free.cell[0], dj * free.cell[1]))
        c = 0.5 * (free.clearance[cells[a, 0], cells[a, 1]] + free.clearance[cells[b, 0], cells[b, 1]])
        w = length * (1.0 + 0.3 / np.maximum(c - guard + 0.1, 0.05))
        rows += [a, b]
        cols += [b, a]
        weights += [w, w]
    graph = csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(cells), len(cells)))
    return graph, cells


def _waypoint_route(rng: np.random.Generator, free: FreeSpace, mask: np.ndarray, guard: float,
                    length: float) -> np.ndarray:
    """(P, 2) xy polyline of at least ``length`` m (unless the free floor is too small to wander that far) through
    cell centres of ``mask``: shortest routes between random waypoints 1-3.5 m apart, each drawn where the route
    so far has been least (an operator covering the room; the walk still crosses itself now and then)."""
    graph, cells = _grid_graph(free, mask, guard)
    xy = free.centre(cells)
    cur = int(rng.integers(len(cells)))
    route, total = [xy[cur]], 0.0
    for _ in range(200):
        if total >= length:
            break
        cost, pred = dijkstra(graph, indices=cur, return_predecessors=True)
        d = np.linalg.norm(xy - xy[cur], axis=1)
        cand = np.flatnonzero(np.isfinite(cost) & (d >= 1.0) & (d <= 3.5))
        if len(cand) == 0:
            cand = np.flatnonzero(np.isfinite(cost) & (d >= 0.3))
        if len(cand) == 0:
            break  # the free floor is a single spot: the camera turns where it stands
        seen = np.stack(route)[:: max(1, len(route) // 400)]
        far = np.min(np.linalg.norm(xy[cand, None] - seen[None], axis=-1), axis=1)
        nxt = int(rng.choice(cand, p=(far + 0.2) ** 2 / ((far + 0.2) ** 2).sum()))
        hops = [nxt]
        while hops[-1] != cur:
            hops.append(int(pred[hops[-1]]))
        leg = xy[hops[::-1][1:]]
        total += float(np.linalg.norm(np.diff(np.concatenate([route[-1:], leg]), axis=0), axis=1).sum())
        route += list(leg)
        cur = nxt
    return np.stack(route)


def _resample(poly: np.ndarray, spacing: float) -> np.ndarray:
    """(P, 2) polyline -> points every ``spacing`` m of arc length along it (at least one point)."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], 1)


def _smooth_route(route: np.ndarray, free: FreeSpace, guard: float) -> np.ndarray:
    """The waypoint route resampled every 2 cm and smoothed (Gaussian, sigma 0.25 m) into a curve without the grid's
    corners; points that the smoothing takes closer than ``guard`` to an obstacle are pulled back onto the route."""
    dense = _resample(route, 0.02)
    if len(dense) < 3:
        return dense
    smooth = ndimage.gaussian_filter1d(dense, 12.5, axis=0, mode="nearest")
    for _ in range(4):
        bad = free.clearance_at(smooth) < guard
        if not bad.any():
            break
        w = ndimage.gaussian_filter1d(bad.astype(np.float64), 5.0, mode="nearest")
        w = np.maximum(w / max(w.max(), 1e-12), bad)[:, None]  # 1 at the bad points, fading out around them
        smooth = w * dense + (1 - w) * smooth
    return smooth


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """(n,) smooth random signal in [-1, 1]: white noise, Gaussian-filtered with ``sigma`` samples, scaled to a
    peak of 1."""
    pad = int(3 * sigma) + 1
    x = ndimage.gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad: pad + n]
    return x / max(float(np.abs(x).max()), 1e-12)


def _sight(free: FreeSpace, xy: np.ndarray) -> np.ndarray:
    """(T, 2) camera xy -> (T, _YAWS) distance (m) to the first occupied cell (wall, furniture) along horizontal
    sight lines in the directions 2 pi k / _YAWS (capped at _SIGHT_MAX)."""
    ang = 2 * np.pi * np.arange(_YAWS) / _YAWS
    r = np.arange(1, int(_SIGHT_MAX / _CELL) + 1) * _CELL  # (S,)
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)  # (Y, 2)
    pts = xy[:, None, None] + r[None, None, :, None] * dirs[None, :, None]  # (T, Y, S, 2)
    ij = np.rint((pts - free.origin) / free.cell).astype(np.int64)
    inside = np.all((ij >= 0) & (ij < np.array(free.occupied.shape)), -1)
    ij = np.clip(ij, 0, np.array(free.occupied.shape) - 1)
    blocked = free.occupied[ij[..., 0], ij[..., 1]] | ~inside  # (T, Y, S)
    first = np.where(blocked.any(-1), blocked.argmax(-1), len(r) - 1)
    return r[first]


def _view_score(sight: np.ndarray) -> np.ndarray:
    """(T, _YAWS) sight -> (T, _YAWS) how good a view each direction gives: sight lines over the field of view
    (+-20 degrees) ending 1-3 m away (walls and furniture at a depth camera's good range) score best."""
    fov = (np.roll(sight, 2, axis=1) + sight + np.roll(sight, -2, axis=1)) / 3
    near = np.minimum(np.roll(sight, 2, axis=1), np.minimum(sight, np.roll(sight, -2, axis=1)))
    return -np.abs(np.log(fov / 1.8)) - 2.0 * np.maximum(0.0, 0.8 - near)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _heading(rng: np.random.Generator, score: np.ndarray, spf: int, max_rate: float) -> np.ndarray:
    """(T,) yaw of the view: turns towards a gaze direction (easing in, at most ``max_rate`` rad per sample),
    dwells there 1-3 fragments, then picks the next gaze direction among the good views (:func:`_view_score`)
    15-60 degrees to either side; a gaze that turns bad (the camera walked up to something) is left early."""
    t_num = len(score)
    ang = 2 * np.pi * np.arange(_YAWS) / _YAWS
    good = score[0] >= score[0].max() - 0.3
    yaw = float(rng.choice(ang[good]) + rng.uniform(-0.1, 0.1))
    gaze, dwell, rate = yaw, int(rng.integers(1, 3)) * spf, 0.0
    out = np.empty(t_num)
    for t in range(t_num):
        k = int(np.rint(gaze / (2 * np.pi / _YAWS))) % _YAWS
        dwell -= int(abs(_wrap(gaze - yaw)) < np.radians(3.0))
        if dwell <= 0 or score[t, k] < min(-1.0, score[t].max() - 2.0):
            off = np.abs(_wrap(ang - yaw))
            ok = (off >= np.radians(15)) & (off <= np.radians(60))
            w = np.exp(3.0 * (score[t] - score[t].max())) * ok
            if w.sum() > 0:
                gaze = float(yaw + _wrap(rng.choice(ang, p=w / w.sum()) + rng.uniform(-0.1, 0.1) - yaw))
            dwell = int(rng.integers(1, 4)) * spf
        want = np.clip(0.15 * _wrap(gaze - yaw), -max_rate, max_rate)
        rate = float(np.clip(0.6 * rate + 0.4 * want + rng.normal(0.0, 0.05 * max_rate), -max_rate, max_rate))
        yaw += rate
        out[t] = yaw
    return out


def scan_path(rng: np.random.Generator, scene: Scene, num: int, samples_per_fragment: int, step_m: float = 0.3,
              step_deg: float = 8.0, clearance: float = 0.5, free: FreeSpace | None = None) -> np.ndarray:
    """(num, 4, 4) camera-to-world poses of a hand-held scan of ``scene``, ``samples_per_fragment`` per fragment.

    Position: a smooth walk (:func:`_waypoint_route`, smoothed) through the free floor (:func:`free_space`) at
    least ``clearance`` from walls and anything on the floor (see :func:`walkable` for cramped rooms), at
    40-100 % of ``step_m`` per fragment (a smoothly varying pace); height 1.3-1.6 m with a slow +-8 cm sway.
    View: the yaw turns towards walls and furniture at 1-3 m (:func:`_heading`) at most 3/4 ``step_deg`` per
    fragment; pitch 8-25 degrees down with +-6 degrees and roll +-4 degrees of smooth jitter, scaled down so
    their change stays within 1/4 ``step_deg`` per fragment. Any two samples ``samples_per_fragment`` apart are
    therefore at most ``step_m`` apart and rotated by at most ``step_deg`` (the pose is
    yaw * pitch * roll, and the rotation angle is sub-additive over the three).
    """
    spf = samples_per_fragment
    free = free_space(scene) if free is None else free
    mask, _, guard = walkable(free, clearance)
    ds = step_m / spf  # the most a sample moves (3-D)
    route = _waypoint_route(rng, free, mask, guard, 1.05 * num * ds + 0.5)
    curve = _smooth_route(route, free, guard)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    pace = 0.7 + 0.3 * _smooth_noise(rng, num, 2.0 * spf)  # 0.4-1.0 of the top speed
    s = np.minimum(np.concatenate([[0.0], np.cumsum(0.95 * ds * pace[1:])]), arc[-1])
    xy = np.stack([np.interp(s, arc, curve[:, 0]), np.interp(s, arc, curve[:, 1])], 1)
    # height: |dz| <= 0.3 ds per sample, so with |dxy| <= 0.95 ds a sample moves at most ds
    sway = _smooth_noise(rng, num, 3.0 * spf)
    dz = np.abs(np.diff(sway)).max(initial=0.0)
    z = rng.uniform(1.3, 1.6) + sway * min(0.08, 0.3 * ds / max(dz, 1e-12))
    # pitch / roll: jitter scaled so |d pitch| + |d roll| <= 1/4 step_deg between samples spf apart
    pitch0 = np.radians(rng.uniform(8.0, 25.0))
    jp, jr = np.radians(6.0) * _smooth_noise(rng, num, 1.5 * spf), np.radians(4.0) * _smooth_noise(rng, num, spf)
    worst = (np.abs(jp[spf:] - jp[:-spf]) + np.abs(jr[spf:] - jr[:-spf])).max(initial=0.0)
    jitter = min(1.0, (1 - _SHARE_YAW) * np.radians(step_deg) / max(worst, 1e-12))
    pitch, roll = -(pitch0 + jitter * jp), jitter * jr
    yaw = _heading(rng, _view_score(_sight(free, xy)), spf, _SHARE_YAW * np.radians(step_deg) / spf)
    pos = np.concatenate([xy, z[:, None]], 1)
    return np.stack([camera_pose(p, a, b, c) for p, a, b, c in zip(pos, yaw, pitch, roll, strict=True)])
