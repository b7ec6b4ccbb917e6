"""Mesh primitives and the triangle soup the synthetic scenes are made of, and ray casting against it.

Shared by the indoor rooms (:mod:`gmonet_jax.data.synthetic.scene`) and the outdoor streets
(:mod:`gmonet_jax.data.synthetic.lidar`). A primitive is a ``(V, F)`` pair: (n, 3) float64 vertices and
(m, 3) int64 triangle indices in a local frame.
"""

from __future__ import annotations

import numpy as np

BOX_FACES = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
                      [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]], np.int64)


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (local frame): (8, 3) vertices, (12, 3) faces."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64)
    return v, BOX_FACES


def cylinder(center_xy, z0, radius, height, segments=16) -> tuple[np.ndarray, np.ndarray]:
    """Closed vertical cylinder standing on z0: side quads and fan caps."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)], 1)
    bottom = np.concatenate([ring, np.full((segments, 1), z0)], 1)
    top = np.concatenate([ring, np.full((segments, 1), z0 + height)], 1)
    centers = np.array([[center_xy[0], center_xy[1], z0], [center_xy[0], center_xy[1], z0 + height]])
    v = np.concatenate([bottom, top, centers])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    cb, ct = 2 * segments, 2 * segments + 1
    caps = np.concatenate([np.stack([np.full(segments, cb), j, i], 1),
                           np.stack([np.full(segments, ct), i + segments, j + segments], 1)])
    return v, np.concatenate([side, caps])


def sphere(center, radius, n_lat=8, n_lon=14) -> tuple[np.ndarray, np.ndarray]:
    """UV sphere (poles included)."""
    lat = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.sin(la) * np.cos(lo), np.sin(la) * np.sin(lo), np.cos(la)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * radius + np.asarray(center)
    nr = n_lat - 1
    idx = 1 + np.arange(nr * n_lon).reshape(nr, n_lon)
    nxt = np.roll(idx, -1, axis=1)
    quads = np.concatenate([np.stack([idx[:-1], idx[1:], nxt[1:]], -1).reshape(-1, 3),
                            np.stack([idx[:-1], nxt[1:], nxt[:-1]], -1).reshape(-1, 3)])
    south = len(v) - 1
    caps = np.concatenate([np.stack([np.zeros(n_lon, np.int64), idx[0], nxt[0]], 1),
                           np.stack([np.full(n_lon, south), nxt[-1], idx[-1]], 1)])
    return v, np.concatenate([quads, caps])


def frustum(center_xy, z0, r_bottom, r_top, height, segments=16) -> tuple[np.ndarray, np.ndarray]:
    """Closed vertical truncated cone standing on z0 (a pot, a bucket, a lamp shade): :func:`cylinder` with its
    top ring scaled to ``r_top``."""
    v, f = cylinder((0.0, 0.0), z0, r_bottom, height, segments)
    v = v.copy()
    v[segments: 2 * segments, :2] *= r_top / r_bottom
    v[:, :2] += np.asarray(center_xy, np.float64)
    return v, f


def ellipsoid(center, radii, n_lat=6, n_lon=10) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned ellipsoid: a unit :func:`sphere` scaled by ``radii`` (x, y, z) and moved to ``center``."""
    v, f = sphere((0.0, 0.0, 0.0), 1.0, n_lat, n_lon)
    return v * np.asarray(radii, np.float64) + np.asarray(center, np.float64), f


def transform_part(part, rotation=None, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A (V, F) part rotated by the (3, 3) ``rotation`` about the local origin, then moved by ``offset``."""
    v, f = part
    if rotation is not None:
        v = v @ np.asarray(rotation, np.float64).T
    return v + np.asarray(offset, np.float64), f


def axis_matrix(axis: int, angle) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the coordinate axis ``axis`` (0: x, 1: y, 2: z)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def yaw_matrix(yaw) -> np.ndarray:
    """(3, 3) rotation by ``yaw`` radians about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


class TriangleSoup:
    """Accumulates triangles; every ``add`` call is one object (for per-object return properties)."""

    def __init__(self):
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.object_of_face: list[np.ndarray] = []
        self.dark: list[bool] = []
        self._nv = 0

    def add(self, parts, yaw=0.0, offset=(0.0, 0.0, 0.0), dark=False):
        """Add one object made of ``parts`` (list of (V, F) in a local frame), rotated by ``yaw`` about z."""
        rot = yaw_matrix(yaw)
        oid = len(self.dark)
        for v, f in parts:
            self.vertices.append(v @ rot.T + np.asarray(offset, np.float64))
            self.faces.append(f + self._nv)
            self.object_of_face.append(np.full(len(f), oid, np.int64))
            self._nv += len(v)
        self.dark.append(bool(dark))

    def arrays(self):
        """(V, 3) float64 vertices, (F, 3) int64 faces, (F,) int64 object of each face, (O,) bool darkness."""
        return (np.concatenate(self.vertices), np.concatenate(self.faces),
                np.concatenate(self.object_of_face), np.asarray(self.dark, bool))


class RayCaster:
    """Ray casting against a triangle mesh (open3d ``RaycastingScene``), numpy in and out."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d  # slow

        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

    def cast(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        """(R, 6) float32 rays (origin, direction) -> {"t_hit" (R,) float32 (inf: no hit; in units of the
        direction's length), "primitive_ids" (R,) uint32, "primitive_normals" (R, 3) float32}."""
        hit = self._rc.cast_rays(self._o3d.core.Tensor(rays))
        return {k: hit[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_normals")}
