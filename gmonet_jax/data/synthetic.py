"""Synthetic indoor benchmark: procedural rooms scanned by a virtual depth camera, in the 3DMatch layout.

The real 3DMatch training set cannot ship with the package, so this module builds a small dataset that behaves
like it - partial, noisy, overlapping depth fragments of cluttered rooms - and writes it in the GeoTransformer
on-disk layout so the *same* 3DMatch source reads it::

    <root>/data/train/<scene>/cloud_bin_<k>.npy        train and val scenes (float32 (N, 3), fragment frame)
    <root>/data/test/<scene>/cloud_bin_<k>.npy         test scenes
    <root>/metadata/{train,val,3DMatch,3DLoMatch}.pkl  list of dicts: frag_id0 (ref), frag_id1 (src), overlap,
                                                       pcd0, pcd1 (paths relative to data/), rotation (3, 3),
                                                       translation (3,), scene_name; ref = R @ src + t
    <root>/metadata/benchmarks/<3DMatch|3DLoMatch>/<scene>/{gt.log, gt.info, gt_overlap.log}
    <root>/synthetic_info.json                         generator version, config, splits, counts

Pipeline per scene (all numpy, vectorised; open3d only for ray casting):

1. :func:`build_scene` - a room (floor, walls, ceiling; 3-8 m) with doors, pictures, radiators, and furniture
   from one of four layouts (cycling with the scene index): ``office`` (a grid of identical desks and chairs:
   repetitive), ``storage`` (identical shelving units along two opposite walls: repetitive, mirror-symmetric),
   ``kitchen`` (a run of identical counter cabinets with wall cabinets above) and ``living`` (a random mix).
   Furniture stands on the floor; clutter (books, cartons, cups, bottles, balls, box piles) rests on table
   tops, counters, shelf boards or the floor.
2. :func:`camera_trajectory` - a hand-held-like loop around the room at 1.2-1.8 m, looking outwards at the
   walls or inwards across the room, with a slow yaw sweep, pitch and roll wobble.
3. :meth:`Renderer.fragment` - ``frames_per_fragment`` depth frames (pinhole camera, all rays of the fragment in
   one ``RaycastingScene.cast_rays`` call), range-dependent axial noise (i.i.d. plus a smooth correlated
   field), dropped returns at grazing incidence,
   on "dark" objects and at random, fused (concatenated) in the camera frame of the fragment's first frame and
   reduced to the 3DMatch resolution: the *first* point of every occupied 2.5 cm voxel, grid
   ``floor(x / 0.025)`` (the rule that reproduces the published 3DMatch test fragments, see SOURCES.md).
4. Pairs: every fragment pair of a scene is screened with a subsampled overlap estimate, then measured with
   :func:`gmonet_jax.data.labels.overlap_ratio` (the loader's definition: fraction of src points with a ref
   point within 3.75 cm under the GT transform) and assigned to the 3DMatch band (> 30 %) or the 3DLoMatch band
   (10-30 %).

Everything is deterministic from ``SyntheticConfig.seed``: each scene draws from its own
``np.random.SeedSequence((seed, split, index))``, files carry no time stamps, pickles use protocol 4 with sorted
dict keys, and the JSON is written with sorted keys.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pickle
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.data.labels import overlap_ratio
from gmonet_jax.geometry import apply_transform, inverse_transform

logger = logging.getLogger(__name__)

SYNTHETIC_VERSION = "v1"
PICKLE_PROTOCOL = 4
INFO_FILE = "synthetic_info.json"
_SPLITS = ("train", "val", "test")
_SPLIT_DIR = {"train": "train", "val": "train", "test": "test"}  # GeoTransformer keeps val scenes in data/train
_INFO_MAX_POINTS = 5000  # 3DMatch gt.info is built from at most 5000 correspondences (1515 of 1623 entries)


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. Counts are per split / per scene; lengths in metres, angles in degrees.

    Attributes:
      seed: master seed; the same seed gives byte-identical files.
      train_scenes, val_scenes, test_scenes: scenes per split (a scene is in exactly one split).
      fragments_per_scene: fragments rendered along each scene's trajectory.
      frames_per_fragment: depth frames fused into one fragment.
      image_width, image_height: depth image size (pixels); the focal length keeps ``fov_deg``.
      fov_deg: horizontal field of view (Kinect v1: 57 degrees).
      min_range, max_range: depth returns outside [min, max] are dropped (m).
      noise_sigma0, noise_sigma_quad: axial noise sigma(z) = sigma0 + quad * (z - 0.4)**2 (m), i.i.d. per pixel.
      noise_correlated: amplitude (in units of sigma(z)) of an extra smooth noise field per frame (wavelengths of
        4-24 pixels), the correlated part of real depth error; 0 disables it.
      grazing_start_deg, grazing_stop_deg: drop probability rises linearly from 0 to 1 between these incidence
        angles (angle between the ray and the surface normal).
      dropout: probability of a random missing return per pixel.
      dark_object_prob, dark_dropout: fraction of objects that return little light, and their drop probability.
      voxel_size: 3DMatch reduction voxel (first point per occupied voxel).
      overlap_radius: radius of the overlap ratio (the loader's ``DataConfig.overlap_radius``).
      high_band, low_band: [lo, hi) overlap bands of the 3DMatch-like and 3DLoMatch-like pair lists.
      max_pairs_per_band: at most this many pairs per scene and band (a seeded random subset).
      room_size: (min, max) room side length.
      loops: how many times the trajectory circles the room over all fragments of a scene.
      fragment_sweep: spacing of a fragment's frames along the trajectory, in units of 1/frames_per_fragment
        of the spacing between consecutive fragments (2.0: a fragment sweeps about twice the fragment spacing,
        so fragment k shares about half its frames' viewpoints with fragment k + 1).
    """

    seed: int = 0
    train_scenes: int = 10
    val_scenes: int = 2
    test_scenes: int = 4
    fragments_per_scene: int = 20
    frames_per_fragment: int = 5
    image_width: int = 160
    image_height: int = 120
    fov_deg: float = 57.0
    min_range: float = 0.4
    max_range: float = 4.0
    noise_sigma0: float = 0.001
    noise_sigma_quad: float = 0.0008
    noise_correlated: float = 1.5
    grazing_start_deg: float = 65.0
    grazing_stop_deg: float = 85.0
    dropout: float = 0.02
    dark_object_prob: float = 0.1
    dark_dropout: float = 0.7
    voxel_size: float = 0.025
    overlap_radius: float = 0.0375
    high_band: tuple[float, float] = (0.3, 1.0)
    low_band: tuple[float, float] = (0.1, 0.3)
    max_pairs_per_band: int = 40
    room_size: tuple[float, float] = (3.0, 8.0)
    loops: float = 1.3
    fragment_sweep: float = 2.0

    def __post_init__(self):
        def _int(name, minimum):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise TypeError(f"SyntheticConfig.{name} must be an int, got {type(v).__name__} {v!r}")
            if v < minimum:
                raise ValueError(f"SyntheticConfig.{name} must be >= {minimum}, got {v}")

        for name in ("train_scenes", "val_scenes", "test_scenes", "max_pairs_per_band"):
            _int(name, 0)
        _int("fragments_per_scene", 2)
        _int("frames_per_fragment", 1)
        _int("image_width", 8)
        _int("image_height", 8)
        _int("seed", 0)
        if self.train_scenes + self.val_scenes + self.test_scenes == 0:
            raise ValueError("SyntheticConfig: train_scenes + val_scenes + test_scenes must be >= 1, got 0")
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"SyntheticConfig.fov_deg must be in [10, 150], got {self.fov_deg}")
        if not 0.0 < self.min_range < self.max_range:
            raise ValueError(f"SyntheticConfig: need 0 < min_range < max_range, got min_range={self.min_range}, "
                             f"max_range={self.max_range}")
        for name in ("noise_sigma0", "noise_sigma_quad", "noise_correlated"):
            if getattr(self, name) < 0:
                raise ValueError(f"SyntheticConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("dropout", "dark_object_prob", "dark_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"SyntheticConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.grazing_start_deg < self.grazing_stop_deg <= 90.0:
            raise ValueError("SyntheticConfig: need 0 <= grazing_start_deg < grazing_stop_deg <= 90, got "
                             f"{self.grazing_start_deg}, {self.grazing_stop_deg}")
        for name in ("voxel_size", "overlap_radius", "loops", "fragment_sweep"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SyntheticConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("high_band", "low_band"):
            band = getattr(self, name)
            if len(band) != 2 or not 0.0 <= band[0] < band[1] <= 1.0:
                raise ValueError(f"SyntheticConfig.{name} must be (lo, hi) with 0 <= lo < hi <= 1, got {band}")
        if self.low_band[1] > self.high_band[0]:
            raise ValueError(f"SyntheticConfig: low_band {self.low_band} and high_band {self.high_band} overlap "
                             "(low_band[1] must be <= high_band[0])")
        lo, hi = self.room_size
        if not 2.5 <= lo <= hi <= 20.0:
            raise ValueError(f"SyntheticConfig.room_size must be (lo, hi) with 2.5 <= lo <= hi <= 20, got "
                             f"{self.room_size}")

    def replace(self, **changes) -> SyntheticConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


DEFAULT_CONFIG = SyntheticConfig()


# ---------------------------------------------------------------------------------------------------------
# Scene construction: triangle soup with one object id per triangle.
# ---------------------------------------------------------------------------------------------------------

_BOX_FACES = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
                       [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]], np.int64)


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (local frame): (8, 3) vertices, (12, 3) faces."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64)
    return v, _BOX_FACES


def _cylinder(center_xy, z0, radius, height, segments=16) -> tuple[np.ndarray, np.ndarray]:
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


def _sphere(center, radius, n_lat=8, n_lon=14) -> tuple[np.ndarray, np.ndarray]:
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


class _Soup:
    """Accumulates triangles; every ``add`` call is one object (for per-object return properties)."""

    def __init__(self):
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.object_of_face: list[np.ndarray] = []
        self.dark: list[bool] = []
        self._nv = 0

    def add(self, parts, yaw=0.0, offset=(0.0, 0.0, 0.0), dark=False):
        """Add one object made of ``parts`` (list of (V, F) in a local frame), rotated by ``yaw`` about z."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        oid = len(self.dark)
        for v, f in parts:
            self.vertices.append(v @ rot.T + np.asarray(offset, np.float64))
            self.faces.append(f + self._nv)
            self.object_of_face.append(np.full(len(f), oid, np.int64))
            self._nv += len(v)
        self.dark.append(bool(dark))

    def arrays(self):
        return (np.concatenate(self.vertices), np.concatenate(self.faces),
                np.concatenate(self.object_of_face), np.asarray(self.dark, bool))


@dataclass(frozen=True)
class Scene:
    """A procedural room: triangle soup + per-triangle object id and per-object darkness (world frame, z up).

    vertices (V, 3) float64, faces (F, 3) int64, face_object (F,) int64, object_dark (O,) bool,
    size (3,) room extent (x, y, z) centred at the origin in x/y with the floor at z = 0, layout name.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    object_dark: np.ndarray
    size: np.ndarray
    layout: str


class _Floor:
    """2-D occupancy of the floor as axis-aligned rectangles (rejection sampling of footprints)."""

    def __init__(self, half_x, half_y):
        self.half = (half_x, half_y)
        self.rects: list[tuple[float, float, float, float]] = []

    def free(self, rect, margin=0.05) -> bool:
        x0, y0, x1, y1 = rect
        hx, hy = self.half
        if x0 < -hx or y0 < -hy or x1 > hx or y1 > hy:
            return False
        return all(x1 + margin <= a0 or a1 + margin <= x0 or y1 + margin <= b0 or b1 + margin <= y0
                   for a0, b0, a1, b1 in self.rects)

    def take(self, rect):
        self.rects.append(rect)


def _footprint(cx, cy, yaw, w, d):
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    ex, ey = (w * c + d * s) / 2, (w * s + d * c) / 2
    return (cx - ex, cy - ey, cx + ex, cy + ey)


def _wall_slot(rng, half, w, d, along=None, wall=None, gap=0.01):
    """Centre and yaw of a w x d footprint with its back against a wall (local +y points into the room)."""
    hx, hy = half
    wall = int(rng.integers(4)) if wall is None else wall
    length = 2 * hx if wall in (0, 2) else 2 * hy
    if along is None:
        along = rng.uniform(-length / 2 + w / 2, length / 2 - w / 2) if length > w else 0.0
    # wall 0: y = -hy (facing +y), 1: x = +hx (facing -x), 2: y = +hy (facing -y), 3: x = -hx (facing +x)
    if wall == 0:
        return along, -hy + d / 2 + gap, 0.0
    if wall == 1:
        return hx - d / 2 - gap, along, np.pi / 2
    if wall == 2:
        return -along, hy - d / 2 - gap, np.pi
    return -hx + d / 2 + gap, -along, -np.pi / 2


def _clutter(rng, x0, x1, y0, y1, z, count):
    """Small objects resting on a horizontal surface [x0, x1] x [y0, y1] at height z (local frame)."""
    parts = []
    for _ in range(count):
        kind = rng.choice(["book", "cup", "bottle", "ball", "carton"], p=[0.3, 0.2, 0.2, 0.1, 0.2])
        cx, cy = rng.uniform(x0 + 0.08, x1 - 0.08), rng.uniform(y0 + 0.08, y1 - 0.08)
        if kind == "book":
            w, d, h = rng.uniform(0.15, 0.3), rng.uniform(0.12, 0.22), rng.uniform(0.02, 0.25)
            parts.append(_box((cx - w / 2, cy - d / 2, z), (cx + w / 2, cy + d / 2, z + h)))
        elif kind == "carton":
            w, d, h = rng.uniform(0.1, 0.35), rng.uniform(0.1, 0.3), rng.uniform(0.08, 0.3)
            parts.append(_box((cx - w / 2, cy - d / 2, z), (cx + w / 2, cy + d / 2, z + h)))
        elif kind == "cup":
            parts.append(_cylinder((cx, cy), z, rng.uniform(0.03, 0.05), rng.uniform(0.08, 0.12), 10))
        elif kind == "bottle":
            r, h = rng.uniform(0.03, 0.05), rng.uniform(0.2, 0.32)
            parts.append(_cylinder((cx, cy), z, r, h, 10))
            parts.append(_cylinder((cx, cy), z + h, r * 0.4, 0.06, 8))
        else:
            r = rng.uniform(0.05, 0.12)
            parts.append(_sphere((cx, cy, z + r), r, 6, 10))
    return parts


def _table(rng, w, d, h, clutter=True):
    top = 0.035
    leg = 0.05
    parts = [_box((-w / 2, -d / 2, h - top), (w / 2, d / 2, h))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - leg), sy * (d / 2 - leg)
            parts.append(_box((x - leg / 2, y - leg / 2, 0.0), (x + leg / 2, y + leg / 2, h - top)))
    if clutter:
        parts += _clutter(rng, -w / 2, w / 2, -d / 2, d / 2, h, int(rng.integers(2, 9)))
    return parts


def _chair(rng, s=0.45):
    h = 0.45
    leg = 0.035
    parts = [_box((-s / 2, -s / 2, h - 0.04), (s / 2, s / 2, h)),
             _box((-s / 2, -s / 2 - 0.04, h), (s / 2, -s / 2, h + 0.45))]  # back rest at local -y
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (s / 2 - leg), sy * (s / 2 - leg)
            parts.append(_box((x - leg / 2, y - leg / 2, 0.0), (x + leg / 2, y + leg / 2, h - 0.04)))
    return parts


def _shelf(rng, w, d, h, boards, clutter=True):
    t = 0.025
    parts = [_box((-w / 2, -d / 2, 0.0), (-w / 2 + t, d / 2, h)), _box((w / 2 - t, -d / 2, 0.0), (w / 2, d / 2, h)),
             _box((-w / 2, -d / 2, 0.0), (w / 2, -d / 2 + t, h))]  # sides and back (back at local -y)
    levels = np.linspace(0.05, h - t, boards)
    for z in levels:
        parts.append(_box((-w / 2 + t, -d / 2 + t, z), (w / 2 - t, d / 2, z + t)))
    if clutter:
        for z in levels[:-1]:
            parts += _clutter(rng, -w / 2 + t, w / 2 - t, -d / 2 + t, d / 2, z + t, int(rng.integers(1, 7)))
    return parts


def _cabinet(rng, w, d, h):
    parts = [_box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))]
    # doors / drawer fronts: thin slabs proud of the front face
    n = int(rng.integers(1, 4))
    edges = np.linspace(-w / 2 + 0.02, w / 2 - 0.02, n + 1)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        parts.append(_box((a + 0.01, d / 2, 0.08), (b - 0.01, d / 2 + 0.02, h - 0.04)))
    if rng.random() < 0.5:
        parts += _clutter(rng, -w / 2, w / 2, -d / 2, d / 2, h, int(rng.integers(1, 6)))
    return parts


def _sofa(rng, w, d):
    return [_box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.42)),
            _box((-w / 2, -d / 2, 0.42), (w / 2, -d / 2 + 0.2, 0.85)),
            _box((-w / 2, -d / 2, 0.42), (-w / 2 + 0.18, d / 2, 0.62)),
            _box((w / 2 - 0.18, -d / 2, 0.42), (w / 2, d / 2, 0.62))]


LAYOUTS = ("office", "storage", "living", "kitchen")


def build_scene(rng: np.random.Generator, room_size: tuple[float, float] = (3.0, 8.0),
                dark_object_prob: float = 0.1, layout: str | None = None) -> Scene:
    """A random furnished room; ``layout`` one of :data:`LAYOUTS` (None: drawn from ``rng``)."""
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {LAYOUTS}")
    sx, sy = rng.uniform(*room_size, size=2)
    sz = rng.uniform(2.5, 3.2)
    hx, hy = sx / 2, sy / 2
    soup = _Soup()
    floor = _Floor(hx, hy)

    def dark():
        return bool(rng.random() < dark_object_prob)

    # shell: floor, ceiling and four walls as six thick slabs (rays hit their inner faces)
    t = 0.1
    soup.add([_box((-hx - t, -hy - t, -t), (hx + t, hy + t, 0.0)),
              _box((-hx - t, -hy - t, sz), (hx + t, hy + t, sz + t))])
    soup.add([_box((-hx - t, -hy - t, 0.0), (hx + t, -hy, sz)), _box((-hx - t, hy, 0.0), (hx + t, hy + t, sz))])
    soup.add([_box((-hx - t, -hy, 0.0), (-hx, hy, sz)), _box((hx, -hy, 0.0), (hx + t, hy, sz))])
    # wall features: a door, pictures / whiteboards (thin panels), a radiator, baseboards
    x, y, yaw = _wall_slot(rng, (hx, hy), 0.9, 0.04, gap=0.0)
    soup.add([_box((-0.45, -0.02, 0.0), (0.45, 0.02, 2.05))], yaw, (x, y, 0.0))
    floor.take(_footprint(x, y + 0.0, yaw, 1.0, 1.0))
    for _ in range(int(rng.integers(1, 4))):
        w, h = rng.uniform(0.4, 1.6), rng.uniform(0.3, 1.0)
        x, y, yaw = _wall_slot(rng, (hx, hy), w, 0.03, gap=0.0)
        z = rng.uniform(1.0, sz - h - 0.2)
        soup.add([_box((-w / 2, -0.015, z), (w / 2, 0.015, z + h))], yaw, (x, y, 0.0), dark())
    if rng.random() < 0.6:
        w = rng.uniform(0.6, 1.2)
        x, y, yaw = _wall_slot(rng, (hx, hy), w, 0.1, gap=0.0)
        soup.add([_box((-w / 2, -0.05, 0.15), (w / 2, 0.05, 0.75))], yaw, (x, y, 0.0))
    soup.add([_box((-hx, -hy, 0.0), (hx, -hy + 0.015, 0.08)), _box((-hx, hy - 0.015, 0.0), (hx, hy, 0.08)),
              _box((-hx, -hy, 0.0), (-hx + 0.015, hy, 0.08)), _box((hx - 0.015, -hy, 0.0), (hx, hy, 0.08))])

    layout = str(rng.choice(LAYOUTS)) if layout is None else layout

    def place_wall(parts_fn, w, d, tries=30, wall=None):
        for _ in range(tries):
            x, y, yaw = _wall_slot(rng, (hx, hy), w, d, wall=wall)
            rect = _footprint(x, y, yaw, w, d)
            if floor.free(rect):
                floor.take(rect)
                soup.add(parts_fn(), yaw, (x, y, 0.0), dark())
                return True
        return False

    def place_free(parts_fn, w, d, tries=30, yaw=None):
        for _ in range(tries):
            a = rng.uniform(0, 2 * np.pi) if yaw is None else yaw
            x, y = rng.uniform(-hx + 0.3, hx - 0.3), rng.uniform(-hy + 0.3, hy - 0.3)
            rect = _footprint(x, y, a, w, d)
            if floor.free(rect):
                floor.take(rect)
                soup.add(parts_fn(), a, (x, y, 0.0), dark())
                return True
        return False

    if layout == "office":
        # a grid of identical desks with identical chairs: repetitive structure
        dw, dd, dh = rng.uniform(1.0, 1.4), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
        nx = max(1, int((sx - 1.4) // (dw + 0.6)))
        ny = max(1, int((sy - 1.4) // (dd + 1.1)))
        xs = (np.arange(nx) - (nx - 1) / 2) * (dw + 0.6)
        ys = (np.arange(ny) - (ny - 1) / 2) * (dd + 1.1)
        for gx in xs:
            for gy in ys:
                rect = _footprint(gx, gy, 0.0, dw, dd + 0.7)
                if floor.free(rect):
                    floor.take(rect)
                    soup.add(_table(rng, dw, dd, dh), 0.0, (gx, gy, 0.0), dark())
                    soup.add(_chair(rng), np.pi, (gx + rng.uniform(-0.1, 0.1), gy + dd / 2 + 0.3, 0.0))
        for _ in range(int(rng.integers(1, 3))):
            place_wall(lambda: _cabinet(rng, 0.8, 0.45, 1.1), 0.8, 0.47)
    elif layout == "storage":
        # identical shelving units side by side along two opposite walls (mirror-symmetric room)
        w, d, h = rng.uniform(0.8, 1.1), rng.uniform(0.3, 0.4), rng.uniform(1.5, 2.1)
        boards = int(rng.integers(4, 6))
        walls = (0, 2) if rng.random() < 0.5 else (1, 3)
        for wall in walls:
            length = sx if wall in (0, 2) else sy
            n = max(1, int((length - 1.2) // (w + 0.02)))
            for k in range(n):
                along = (k - (n - 1) / 2) * (w + 0.02)
                x, y, yaw = _wall_slot(rng, (hx, hy), w, d, along=along, wall=wall)
                rect = _footprint(x, y, yaw, w, d)
                if floor.free(rect, margin=0.0):
                    floor.take(rect)
                    soup.add(_shelf(rng, w, d, h, boards), yaw, (x, y, 0.0), dark())
        place_free(lambda: _table(rng, 1.2, 0.7, 0.75), 1.2, 0.7)
    elif layout == "kitchen":
        # a continuous counter run (identical base cabinets) with wall cabinets above on one or two walls,
        # cluttered counter tops, a table with chairs in the room
        for wall in rng.permutation(4)[: int(rng.integers(1, 3))]:
            length = sx if wall in (0, 2) else sy
            n = max(1, int((length - 1.4) // 0.6))
            for k in range(n):
                along = (k - (n - 1) / 2) * 0.6
                x, y, yaw = _wall_slot(rng, (hx, hy), 0.6, 0.62, along=along, wall=int(wall))
                rect = _footprint(x, y, yaw, 0.6, 0.62)
                if floor.free(rect, margin=0.0):
                    floor.take(rect)
                    parts = _cabinet(rng, 0.6, 0.6, 0.9)[:2]  # carcass + one door, no random top clutter
                    parts.append(_box((-0.3, -0.3, 0.9), (0.3, 0.32, 0.93)))  # worktop
                    parts += _clutter(rng, -0.3, 0.3, -0.3, 0.3, 0.93, int(rng.integers(0, 4)))
                    if rng.random() < 0.8:  # wall cabinet fixed to the wall above the counter
                        parts.append(_box((-0.3, -0.3, 1.45), (0.3, 0.05, 2.15)))
                        parts.append(_box((-0.28, 0.05, 1.47), (0.28, 0.07, 2.13)))
                    soup.add(parts, yaw, (x, y, 0.0), dark())
        place_free(lambda: _table(rng, rng.uniform(0.8, 1.4), rng.uniform(0.7, 0.9), 0.75), 1.4, 0.9)
        for _ in range(int(rng.integers(2, 5))):
            place_free(lambda: _chair(rng), 0.5, 0.55)
    else:
        place_wall(lambda: _sofa(rng, rng.uniform(1.6, 2.2), 0.85), 2.2, 0.85)
        place_free(lambda: _table(rng, rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9), rng.uniform(0.4, 0.76)),
                   1.4, 0.9)
        for _ in range(int(rng.integers(1, 3))):
            w = rng.uniform(0.7, 1.1)
            place_wall(lambda w=w: _shelf(rng, w, 0.35, rng.uniform(1.2, 2.0), int(rng.integers(3, 6))), w, 0.35)
        for _ in range(int(rng.integers(1, 3))):
            w = rng.uniform(0.5, 1.2)
            place_wall(lambda w=w: _cabinet(rng, w, 0.5, rng.uniform(0.5, 1.0)), w, 0.52)
        for _ in range(int(rng.integers(1, 4))):
            place_free(lambda: _chair(rng), 0.5, 0.55)
    # free-standing clutter on the floor: bins, lamps, balls, boxes, a standing panel (screen)
    for _ in range(int(rng.integers(6, 14))):
        kind = rng.choice(["bin", "lamp", "ball", "box", "pile", "panel"], p=[0.2, 0.1, 0.15, 0.2, 0.2, 0.15])
        if kind == "bin":
            r, h = rng.uniform(0.12, 0.3), rng.uniform(0.3, 0.9)
            place_free(lambda r=r, h=h: [_cylinder((0.0, 0.0), 0.0, r, h)], 2 * r, 2 * r)
        elif kind == "lamp":
            h = rng.uniform(1.2, 1.7)
            # tall items stand by the walls so the camera loop never passes through them
            place_wall(lambda h=h: [_cylinder((0.0, 0.0), 0.0, 0.15, 0.03), _cylinder((0.0, 0.0), 0.03, 0.015, h),
                                    _cylinder((0.0, 0.0), h, 0.18, 0.25)], 0.36, 0.36)
        elif kind == "ball":
            r = rng.uniform(0.1, 0.35)
            place_free(lambda r=r: [_sphere((0.0, 0.0, r), r)], 2 * r, 2 * r)
        elif kind == "box":
            w, d, h = rng.uniform(0.3, 0.8, size=3)
            place_free(lambda w=w, d=d, h=h: [_box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))], w, d)
        elif kind == "pile":  # a stack of 2-4 boxes, each resting on the one below, turned a little
            base = rng.uniform(0.35, 0.7)

            def pile(base=base):
                parts, z, size = [], 0.0, base
                for _ in range(int(rng.integers(2, 5))):
                    h, a = rng.uniform(0.15, 0.4), rng.uniform(-0.4, 0.4)
                    c, s = np.cos(a), np.sin(a)
                    v, f = _box((-size / 2, -size * 0.4, z), (size / 2, size * 0.4, z + h))
                    parts.append((v @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T, f))
                    z, size = z + h, size * rng.uniform(0.6, 0.9)
                return parts

            place_free(pile, base * 1.1, base * 1.1)
        else:
            w, h = rng.uniform(0.8, 1.6), rng.uniform(1.0, 1.6)
            place_wall(lambda w=w, h=h: [_box((-w / 2, -0.015, 0.1), (w / 2, 0.015, 0.1 + h)),
                                         _box((-w / 2, -0.2, 0.0), (-w / 2 + 0.05, 0.2, 0.1)),
                                         _box((w / 2 - 0.05, -0.2, 0.0), (w / 2, 0.2, 0.1))], w, 0.4)
    v, f, fo, dk = soup.arrays()
    return Scene(v, f, fo, dk, np.array([sx, sy, sz]), layout)


# ---------------------------------------------------------------------------------------------------------
# Camera and rendering
# ---------------------------------------------------------------------------------------------------------

def _camera_pose(position, yaw, pitch, roll) -> np.ndarray:
    """Camera-to-world 4x4 (camera x right, y down, z forward; world z up)."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], 1)
    pose[:3, 3] = position
    return pose


def camera_trajectory(rng: np.random.Generator, scene: Scene, num: int, loops: float = 1.0) -> np.ndarray:
    """(num, 4, 4) camera-to-world poses along a loop around the room, looking outwards at the walls.

    Position: an ellipse about the room centre (kept >= 0.8 m from the walls) with a slow radial wobble;
    height 1.2-1.8 m; yaw = outward (or, per scene with probability 1/2, inward: across the room) heading
    plus a sinusoidal look-around sweep; pitch 8-28 degrees down;
    roll within +-4 degrees.
    """
    sx, sy, _ = scene.size
    ax = max(0.2, rng.uniform(0.3, 0.6) * (sx / 2 - 0.8))
    ay = max(0.2, rng.uniform(0.3, 0.6) * (sy / 2 - 0.8))
    s = np.arange(num) / num * loops + rng.uniform()
    phase = 2 * np.pi * s
    wobble = 1.0 + 0.15 * np.sin(3 * phase + rng.uniform(0, 2 * np.pi))
    pos = np.stack([ax * wobble * np.cos(phase), ay * wobble * np.sin(phase),
                    rng.uniform(1.3, 1.7) + 0.15 * np.sin(2 * phase + rng.uniform(0, 2 * np.pi))], 1)
    # look outwards at the nearest walls, or inwards across the room (a scan of the opposite side)
    yaw = phase + (np.pi if rng.random() < 0.5 else 0.0) + 0.5 * np.sin(5 * phase + rng.uniform(0, 2 * np.pi))
    pitch = -np.radians(18.0 + 10.0 * np.sin(4 * phase + rng.uniform(0, 2 * np.pi)))
    roll = np.radians(4.0) * np.sin(7 * phase + rng.uniform(0, 2 * np.pi))
    return np.stack([_camera_pose(p, a, b, c) for p, a, b, c in zip(pos, yaw, pitch, roll, strict=True)])


class Renderer:
    """Depth camera over one scene (open3d ``RaycastingScene``)."""

    def __init__(self, scene: Scene, cfg: SyntheticConfig):
        import open3d as o3d  # lazy: slow import

        self._o3d = o3d
        self.scene = scene
        self.cfg = cfg
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.core.Tensor(scene.vertices.astype(np.float32)),
                               o3d.core.Tensor(scene.faces.astype(np.uint32)))
        w, h = cfg.image_width, cfg.image_height
        f = (w / 2) / np.tan(np.radians(cfg.fov_deg) / 2)
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        # unnormalised camera rays with z = 1: the hit distance is the depth z
        self.rays_cam = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1).reshape(-1, 3)

    def depth_frames(self, poses: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Noisy depth of every pixel of every pose: ((P, H*W) depth in m, NaN = no return; (P, H*W) valid)."""
        cfg = self.cfg
        p, n = len(poses), len(self.rays_cam)
        dirs = self.rays_cam[None] @ poses[:, :3, :3].transpose(0, 2, 1)  # (P, N, 3) world
        origins = np.broadcast_to(poses[:, None, :3, 3], dirs.shape)
        rays = np.concatenate([origins, dirs], -1).reshape(-1, 6).astype(np.float32)
        hit = self._rc.cast_rays(self._o3d.core.Tensor(rays))
        depth = hit["t_hit"].numpy().reshape(p, n).astype(np.float64)
        normals = hit["primitive_normals"].numpy().reshape(p, n, 3).astype(np.float64)
        prim = hit["primitive_ids"].numpy().reshape(p, n).astype(np.int64)
        finite = np.isfinite(depth)
        cos_inc = np.abs((normals * dirs).sum(-1)) / np.linalg.norm(dirs, axis=-1)
        angle = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
        p_graze = np.clip((angle - cfg.grazing_start_deg) / (cfg.grazing_stop_deg - cfg.grazing_start_deg), 0, 1)
        dark = np.zeros((p, n), bool)
        dark[finite] = self.scene.object_dark[self.scene.face_object[prim[finite]]]
        p_drop = 1.0 - (1.0 - p_graze) * (1.0 - cfg.dropout) * np.where(dark, 1.0 - cfg.dark_dropout, 1.0)
        keep = finite & (rng.random((p, n)) >= p_drop)
        z = np.where(finite, depth, 0.0)
        sigma = cfg.noise_sigma0 + cfg.noise_sigma_quad * (z - 0.4) ** 2
        z = z + sigma * (rng.standard_normal((p, n)) + cfg.noise_correlated * self._smooth_field(p, rng))
        keep &= (z >= cfg.min_range) & (z <= cfg.max_range)
        return np.where(keep, z, np.nan), keep

    def _smooth_field(self, p: int, rng: np.random.Generator) -> np.ndarray:
        """(P, H*W) unit-variance, spatially correlated noise: per frame a sum of 6 random plane waves with
        wavelengths of 4-24 pixels (the low-frequency depth wobble of structured-light sensors and of TSDF fusion
        of misaligned frames, which bends planes at the centimetre scale)."""
        w, h = self.cfg.image_width, self.cfg.image_height
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)  # (N, 2)
        k = 6
        ang = rng.uniform(0, 2 * np.pi, (p, k))
        freq = 1.0 / rng.uniform(4.0, 24.0, (p, k))
        wave = np.stack([np.cos(ang), np.sin(ang)], -1) * freq[..., None]  # (P, k, 2) cycles per pixel
        phase = rng.uniform(0, 2 * np.pi, (p, k))
        field = np.sin(2 * np.pi * (wave @ uv.T) + phase[..., None]).sum(1)
        return field * np.sqrt(2.0 / k)

    def fragment(self, poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Fuse the frames at ``poses`` in the camera frame of ``poses[0]`` and voxel-reduce: (N, 3) float32."""
        depth, keep = self.depth_frames(poses, rng)
        to_frag = inverse_transform(poses[0])[None] @ poses  # (P, 4, 4) frame -> fragment
        pts_cam = depth[..., None] * self.rays_cam[None]  # (P, N, 3)
        pts = pts_cam @ to_frag[:, :3, :3].transpose(0, 2, 1) + to_frag[:, None, :3, 3]
        return voxel_first_point(pts[keep].astype(np.float32), self.cfg.voxel_size)


def voxel_first_point(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """The first point (in input order) of every occupied voxel of the grid ``floor(x / voxel_size)``.

    points: (N, 3) float32 -> (M, 3) float32, M <= N, input order kept (the 3DMatch benchmark rule).
    """
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = np.floor(points.astype(np.float64) / voxel_size).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


# ---------------------------------------------------------------------------------------------------------
# Pairs, information matrices and files
# ---------------------------------------------------------------------------------------------------------

def information_matrix(src: np.ndarray, ref: np.ndarray, transform: np.ndarray, radius: float,
                       rng: np.random.Generator, max_points: int = _INFO_MAX_POINTS) -> np.ndarray:
    """6x6 information matrix of a pair in the 3DMatch / Redwood ``gt.info`` convention.

    Correspondences: src points moved into the ref frame whose nearest ref point is within ``radius``, a
    seeded random subset of at most ``max_points`` (3DMatch caps at 5000). For each point p (ref frame) the
    Jacobian of a small motion (translation first, then rotation) is J = [I | -[p]_x]; info = sum_p J^T J, so
    info[:3, :3] = n I and e^T info e / n is the mean squared displacement of the overlap under a small error e.
    """
    moved = apply_transform(np.asarray(src, np.float64), np.asarray(transform, np.float64))
    dist, _ = cKDTree(np.asarray(ref, np.float64)).query(moved, k=1, distance_upper_bound=radius)
    p = moved[np.isfinite(dist)]
    if len(p) > max_points:
        p = p[np.sort(rng.choice(len(p), max_points, replace=False))]
    n = len(p)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    info = np.zeros((6, 6))
    info[:3, :3] = n * np.eye(3)
    cross = np.array([[0.0, z.sum(), -y.sum()], [-z.sum(), 0.0, x.sum()], [y.sum(), -x.sum(), 0.0]])
    info[:3, 3:] = cross
    info[3:, :3] = cross.T
    info[3:, 3:] = (p ** 2).sum() * np.eye(3) - p.T @ p
    return info


def _estimate_overlaps(world: list[np.ndarray], trees: list[cKDTree], radius: float, stride: int = 4
                       ) -> dict[tuple[int, int], float]:
    """Cheap overlap estimate for every pair (i < j) with intersecting bounds (every ``stride``-th src point)."""
    lo = np.stack([w.min(0) if len(w) else np.full(3, np.inf) for w in world]) - radius
    hi = np.stack([w.max(0) if len(w) else np.full(3, -np.inf) for w in world]) + radius
    out = {}
    usable = [len(w) >= 100 for w in world]  # a camera facing a nearby surface can return almost nothing
    for i in range(len(world)):
        for j in range(i + 1, len(world)):
            if not (usable[i] and usable[j]) or np.any(lo[j] > hi[i]) or np.any(lo[i] > hi[j]):
                continue
            q = world[j][::stride]
            d, _ = trees[i].query(q, k=1, distance_upper_bound=radius)
            out[(i, j)] = float(np.isfinite(d).mean())
    return out


def select_pairs(fragments: list[np.ndarray], poses: np.ndarray, cfg: SyntheticConfig,
                 rng: np.random.Generator) -> dict[str, list[tuple[int, int, float, np.ndarray]]]:
    """Pairs of one scene per band: {"high": [(ref i, src j, overlap, T_ij src->ref)], "low": [...]}.

    Overlap is :func:`gmonet_jax.data.labels.overlap_ratio` of the stored float32 fragments under
    ``T_ij = inv(P_i) @ P_j``; at most ``max_pairs_per_band`` pairs per band (seeded subset), sorted by (i, j).
    """
    world = [apply_transform(f.astype(np.float64), pose) for f, pose in zip(fragments, poses, strict=True)]
    trees = [cKDTree(w) for w in world]
    est = _estimate_overlaps(world, trees, cfg.overlap_radius)
    bands = {"high": cfg.high_band, "low": cfg.low_band}
    margin = 0.05
    cand = sorted(k for k, v in est.items()
                  if any(b[0] - margin <= v < b[1] + margin for b in bands.values()))
    order = rng.permutation(len(cand))
    out: dict[str, list] = {"high": [], "low": []}
    for idx in order:
        if all(len(v) >= cfg.max_pairs_per_band for v in out.values()):
            break
        i, j = cand[idx]
        if len(fragments[i]) == 0 or len(fragments[j]) == 0:
            continue
        t = inverse_transform(poses[i]) @ poses[j]
        ov = overlap_ratio(fragments[j], fragments[i], t, cfg.overlap_radius)
        for name, (lo, hi) in bands.items():
            if lo <= ov < hi and len(out[name]) < cfg.max_pairs_per_band:
                out[name].append((i, j, ov, t))
    return {k: sorted(v, key=lambda e: (e[0], e[1])) for k, v in out.items()}


def _fmt_row(values) -> str:
    return "\t ".join(f"{float(v): .8e}" for v in values) + "\t\n"


def _write_gt(folder: Path, pairs, fragments, num_frags: int, rng: np.random.Generator, radius: float):
    folder.mkdir(parents=True, exist_ok=True)
    log, info, ovl = [], [], []
    for i, j, ov, t in pairs:
        head = f"{i}\t {j}\t {num_frags}\t\n"
        t = t.copy()
        t[3] = [0.0, 0.0, 0.0, 1.0]
        log.append(head + "".join(_fmt_row(r) for r in t))
        m = information_matrix(fragments[j], fragments[i], t, radius, rng)
        info.append(head + "".join(_fmt_row(r) for r in m))
        ovl.append(f"{i},{j},{ov:.4f}\n")
    (folder / "gt.log").write_text("".join(log))
    (folder / "gt.info").write_text("".join(info))
    (folder / "gt_overlap.log").write_text("".join(ovl))


def _pair_record(split: str, scene: str, i: int, j: int, ov: float, t: np.ndarray) -> dict[str, Any]:
    d = _SPLIT_DIR[split]
    rec = {"frag_id0": int(i), "frag_id1": int(j), "overlap": float(ov),
           "pcd0": f"{d}/{scene}/cloud_bin_{i}.npy", "pcd1": f"{d}/{scene}/cloud_bin_{j}.npy",
           "rotation": np.ascontiguousarray(t[:3, :3], np.float64),
           "translation": np.ascontiguousarray(t[:3, 3], np.float64), "scene_name": scene}
    return dict(sorted(rec.items()))


def scene_names(cfg: SyntheticConfig) -> dict[str, list[str]]:
    counts = {"train": cfg.train_scenes, "val": cfg.val_scenes, "test": cfg.test_scenes}
    return {s: [f"synth-{s}-{k:03d}" for k in range(counts[s])] for s in _SPLITS}


def generate_scene(cfg: SyntheticConfig, split: str, index: int):
    """Scene, fragment poses (F, 4, 4) camera->world, fragments (list of (N, 3) float32) and pair bands."""
    ss = np.random.SeedSequence((cfg.seed, _SPLITS.index(split), index))
    scene_rng, traj_rng, render_rng, pair_rng, info_rng = (np.random.default_rng(s) for s in ss.spawn(5))
    # layouts cycle with the scene index, so every split with >= 4 scenes holds all four
    scene = build_scene(scene_rng, cfg.room_size, cfg.dark_object_prob, LAYOUTS[index % len(LAYOUTS)])
    nf, nk = cfg.fragments_per_scene, cfg.frames_per_fragment
    # frames of fragment k sweep [k, k + fragment_sweep) fragment spacings of the trajectory
    fine = camera_trajectory(traj_rng, scene, nf * nk, cfg.loops)  # nk samples per fragment spacing
    renderer = Renderer(scene, cfg)
    frames = np.arange(nk) * cfg.fragment_sweep
    fragments, poses = [], []
    for k in range(nf):
        idx = np.round(k * nk + frames).astype(np.int64) % (nf * nk)
        frag_poses = fine[idx]
        fragments.append(renderer.fragment(frag_poses, render_rng))
        poses.append(frag_poses[0])
    poses = np.stack(poses)
    pairs = select_pairs(fragments, poses, cfg, pair_rng)
    return scene, poses, fragments, pairs, info_rng


def generate_dataset(out: str | Path, cfg: SyntheticConfig = DEFAULT_CONFIG, *, progress: bool = True,
                     replace: bool = False) -> Path:
    """Generate the dataset described by ``cfg`` into the new directory ``out`` (atomically) and return it.

    The files are written to a temporary sibling directory that is renamed to ``out`` at the end, so an
    interrupted run never leaves a partial dataset. Raises FileExistsError when ``out`` already exists, unless
    ``replace`` (the old dataset is replaced once the new one is complete).
    """
    if not isinstance(cfg, SyntheticConfig):
        raise TypeError(f"cfg must be a SyntheticConfig, got {type(cfg).__name__}")
    return write_directory_atomically(out, lambda tmp: _generate_into(tmp, cfg, progress), replace=replace)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(out: str | Path, log=None) -> list[Path]:
    """Delete the temporary ``.<name>.partial-<pid>-*`` siblings of ``out`` left by killed generator runs (their
    process is gone; folders of the older, pid-less naming when over an hour old). Returns what was removed."""
    out = Path(out)
    removed = []
    if not out.parent.is_dir():
        return removed
    for p in out.parent.glob(f".{out.name}.partial-*"):
        if not p.is_dir():
            continue
        tag = p.name[len(f".{out.name}.partial-"):].split("-", 1)[0]
        stale = (not _pid_alive(int(tag))) if tag.isdigit() else (time.time() - p.stat().st_mtime > 3600)
        if stale:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            if log is not None:
                log(f"removed {p}, left by an interrupted run")
    return removed


def write_directory_atomically(out: str | Path, fill, *, replace: bool = False) -> Path:
    """Create the new directory ``out`` by ``fill(tmp)`` into a temporary sibling that is renamed at the end.

    An interrupted or failing ``fill`` leaves nothing behind (a kill -9 leaves the temporary folder, which the
    next call removes: it is named after its process). Raises FileExistsError when ``out`` exists, unless
    ``replace`` (the old directory is then swapped out only once the new one is complete, and deleted).
    """
    out = Path(out)
    if out.exists() and not replace:
        raise FileExistsError(f"generate_dataset: output directory already exists: {out} (remove it or choose "
                              "another --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out, log=logger.warning)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
    try:
        fill(tmp)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-old-", dir=out.parent))
            os.replace(out, old / "data")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _generate_into(root: Path, cfg: SyntheticConfig, progress: bool) -> None:
    from tqdm.auto import tqdm

    names = scene_names(cfg)
    total = sum(len(v) for v in names.values()) * cfg.fragments_per_scene
    meta: dict[str, list] = {"train": [], "val": [], "3DMatch": [], "3DLoMatch": []}
    stats: dict[str, Any] = {"scenes": {}, "pairs": {}}
    bar = tqdm(total=total, desc="synthetic 3DMatch fragments", unit="frag", disable=not progress)
    try:
        for split in _SPLITS:
            for index, scene_name in enumerate(names[split]):
                bar.set_postfix_str(scene_name)
                scene, poses, fragments, pairs, info_rng = generate_scene(cfg, split, index)
                bar.update(cfg.fragments_per_scene)
                folder = root / "data" / _SPLIT_DIR[split] / scene_name
                folder.mkdir(parents=True, exist_ok=True)
                for k, frag in enumerate(fragments):
                    np.save(folder / f"cloud_bin_{k}.npy", np.ascontiguousarray(frag, np.float32))
                poses_lines = "".join(f"{k}\n" + "".join(_fmt_row(r) for r in p) for k, p in enumerate(poses))
                (folder / "poses.log").write_text(poses_lines)
                stats["scenes"][scene_name] = {"split": split, "layout": scene.layout,
                                               "size": [round(float(s), 4) for s in scene.size],
                                               "points": [int(len(f)) for f in fragments],
                                               "high_pairs": len(pairs["high"]), "low_pairs": len(pairs["low"])}
                if split == "test":
                    for band, bench in (("high", "3DMatch"), ("low", "3DLoMatch")):
                        meta[bench] += [_pair_record(split, scene_name, *p) for p in pairs[band]]
                        _write_gt(root / "metadata" / "benchmarks" / bench / scene_name, pairs[band], fragments,
                                  cfg.fragments_per_scene, info_rng, cfg.overlap_radius)
                else:
                    both = sorted(pairs["high"] + pairs["low"], key=lambda e: (e[0], e[1]))
                    meta[split] += [_pair_record(split, scene_name, *p) for p in both]
    finally:
        bar.close()
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    for name, records in meta.items():
        with open(root / "metadata" / f"{name}.pkl", "wb") as fh:
            pickle.dump(records, fh, protocol=PICKLE_PROTOCOL)
        stats["pairs"][name] = len(records)
    info = {"generator": "gmonet_jax.data.synthetic", "version": SYNTHETIC_VERSION, "config": cfg.to_dict(),
            "splits": names, **stats}
    (root / INFO_FILE).write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")


def default_cache_dir(seed: int = 0) -> Path:
    """``$GMONET_CACHE/synthetic3dmatch-v1-seed<seed>`` (default base: ``~/.cache/gmonet_jax``)."""
    base = os.environ.get("GMONET_CACHE")
    base_dir = Path(base).expanduser() if base else Path.home() / ".cache" / "gmonet_jax"
    return base_dir / f"synthetic3dmatch-{SYNTHETIC_VERSION}-seed{seed}"


def is_complete(root: str | Path) -> bool:
    """True when ``root`` holds a finished synthetic dataset (its info file is written last)."""
    root = Path(root)
    return (root / INFO_FILE).is_file() and (root / "metadata" / "train.pkl").is_file()


def ensure_default_dataset(root: Path | None = None, *, seed: int = 0, progress: bool = True,
                           config: SyntheticConfig | None = None) -> Path:
    """Return the root of the default synthetic dataset, generating it first when it is absent.

    root: where the dataset lives (default :func:`default_cache_dir`). A directory that exists but is not a
    finished synthetic dataset raises FileExistsError instead of being overwritten. config: what to generate
    (default ``DEFAULT_CONFIG``; its seed is replaced by ``seed``). An existing complete dataset is reused as is.
    """
    root = default_cache_dir(seed) if root is None else Path(root)
    if is_complete(root):
        return root
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists but is not a complete synthetic dataset (no {INFO_FILE}); remove it "
                              "or pass another root")
    if root.exists():
        root.rmdir()
    cfg = (DEFAULT_CONFIG if config is None else config).replace(seed=seed)
    logger.warning(f"generating the synthetic 3DMatch-layout dataset ({_size(cfg)}) into {root}; this runs once "
                   "and is reused afterwards")
    try:
        return generate_dataset(root, cfg, progress=progress)
    except (FileExistsError, OSError):
        if is_complete(root):  # another process finished first
            return root
        raise


def _size(cfg: SyntheticConfig) -> str:
    scenes = cfg.train_scenes + cfg.val_scenes + cfg.test_scenes
    return (f"{cfg.train_scenes}/{cfg.val_scenes}/{cfg.test_scenes} train/val/test scenes, "
            f"{scenes * cfg.fragments_per_scene} fragments")


# ---------------------------------------------------------------------------------------------------------
# Realism statistics and preview
# ---------------------------------------------------------------------------------------------------------

PLANAR_K = 30
PLANAR_THRESHOLD = 0.01
OVERLAP_BINS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def planar_fraction(points: np.ndarray, k: int = PLANAR_K, threshold: float = PLANAR_THRESHOLD) -> float:
    """Fraction of points whose k-NN neighbourhood is planar.

    For each point, the eigenvalues l1 <= l2 <= l3 of the covariance of its k nearest neighbours (itself
    included) give the surface variation l1 / (l1 + l2 + l3) (0 on a perfect plane, 1/3 for isotropic
    scatter); a point is planar when it is below ``threshold``.
    """
    pts = np.asarray(points, np.float64)
    if len(pts) < k:
        raise ValueError(f"planar_fraction: need at least k={k} points, got {len(pts)}")
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]  # (N, k, 3)
    nb = nb - nb.mean(1, keepdims=True)
    cov = nb.transpose(0, 2, 1) @ nb / k
    ev = np.linalg.eigvalsh(cov)  # ascending
    variation = ev[:, 0] / np.maximum(ev.sum(1), 1e-18)
    return float(np.mean(variation < threshold))


def cloud_statistics(fragments: list[np.ndarray], overlaps: list[float]) -> dict[str, Any]:
    """Per-fragment point counts, depth, planar fraction and the overlap histogram of a set of pairs."""
    counts = np.array([len(f) for f in fragments])
    planar = np.array([planar_fraction(f) for f in fragments])
    depth = np.array([float(np.median(f[:, 2])) for f in fragments])
    extent = np.array([float(np.linalg.norm(np.percentile(f, 95, 0) - np.percentile(f, 5, 0))) for f in fragments])
    hist, _ = np.histogram(np.asarray(overlaps, np.float64), bins=np.asarray(OVERLAP_BINS))
    return {
        "fragments": int(len(fragments)), "pairs": int(len(overlaps)),
        "points_mean": float(counts.mean()), "points_median": float(np.median(counts)),
        "points_min": int(counts.min()), "points_max": int(counts.max()),
        "planar_fraction_mean": float(planar.mean()), "planar_fraction_min": float(planar.min()),
        "planar_fraction_max": float(planar.max()),
        "median_depth_mean": float(depth.mean()), "extent_5_95_mean": float(extent.mean()),
        "overlap_bins": list(OVERLAP_BINS), "overlap_hist": [int(h) for h in hist],
        "overlap_mean": float(np.mean(overlaps)) if len(overlaps) else float("nan"),
    }


def synthetic_statistics(root: str | Path, split: str = "test", max_fragments: int | None = 40) -> dict[str, Any]:
    """:func:`cloud_statistics` of a generated split ("train", "val" or "test": 3DMatch + 3DLoMatch pairs)."""
    from gmonet_jax.data.sources import load_3dmatch_metadata

    root = Path(root)
    names = {"train": ["train"], "val": ["val"], "test": ["3DMatch", "3DLoMatch"]}
    if split not in names:
        raise ValueError(f"unknown split {split!r}; choose one of {sorted(names)}")
    records = [r for n in names[split] for r in load_3dmatch_metadata(root / "metadata" / f"{n}.pkl")]
    if not records:
        raise ValueError(f"{root}: the {split} split has no pairs (generated with 0 {split} scenes?)")
    paths = sorted({p for r in records for p in (r["ref_path"], r["src_path"])})
    if max_fragments is not None and len(paths) > max_fragments:
        paths = [paths[k] for k in np.linspace(0, len(paths) - 1, max_fragments).round().astype(int)]
    frags = [np.load(root / "data" / p) for p in paths]
    return cloud_statistics(frags, [r["overlap"] for r in records])


def real_statistics(folder: str | Path) -> dict[str, Any]:
    """:func:`cloud_statistics` of the real 3DMatch pair files ``<scene>__<ref>__<src>.npz`` in ``folder``."""
    files = sorted(Path(folder).glob("*__*__*.npz"))
    if not files:
        raise FileNotFoundError(f"no 3DMatch pair files <scene>__<ref>__<src>.npz in {folder}")
    frags: dict[tuple[str, int], np.ndarray] = {}
    overlaps = []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            scene = str(z["scene"])
            frags.setdefault((scene, int(z["ref_id"])), z["ref"])
            frags.setdefault((scene, int(z["src_id"])), z["src"])
            overlaps.append(float(z["overlap"]))
    return cloud_statistics([frags[k] for k in sorted(frags)], overlaps)


def render_preview(root: str | Path, png: str | Path, scene: str | None = None, max_points: int = 60000) -> Path:
    """Save a picture of one generated scene (all its fragments fused, top view and side view, coloured by
    height) and of one 3DMatch and one 3DLoMatch pair (ref blue, src orange, src moved by the GT transform)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gmonet_jax.data.sources import load_3dmatch_metadata

    root = Path(root)
    info = json.loads((root / INFO_FILE).read_text())
    test = [r for n in ("3DMatch", "3DLoMatch") for r in load_3dmatch_metadata(root / "metadata" / f"{n}.pkl")]
    train = load_3dmatch_metadata(root / "metadata" / "train.pkl")
    records = test or train
    if not records:
        raise ValueError(f"{root}: no pairs to preview")
    scene = scene or records[0]["scene"]
    split = info["scenes"][scene]["split"] if scene in info["scenes"] else None
    if split is None:
        raise ValueError(f"unknown scene {scene!r}; scenes: {sorted(info['scenes'])}")
    folder = root / "data" / _SPLIT_DIR[split] / scene
    poses = _read_poses(folder / "poses.log")
    world = np.concatenate([apply_transform(np.load(folder / f"cloud_bin_{k}.npy").astype(np.float64), p)
                            for k, p in enumerate(poses)])
    world = world[np.random.default_rng(0).permutation(len(world))[:max_points]]
    fig = plt.figure(figsize=(16, 9))
    ax = fig.add_subplot(2, 3, 1)
    low = world[world[:, 2] < 2.0]  # drop the ceiling
    above = low[low[:, 2] > 0.04]  # and the floor in the top view
    ax.scatter(above[:, 0], above[:, 1], c=above[:, 2], s=0.3, cmap="viridis")
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], "r.-", lw=0.8, ms=3)
    ax.quiver(poses[:, 0, 3], poses[:, 1, 3], poses[:, 0, 2], poses[:, 1, 2], color="r", scale=15, width=0.004)
    ax.set_aspect("equal")
    ax.set_title(f"{scene} ({info['scenes'][scene]['layout']}): top view without floor/ceiling,\n"
                 "colour = height; camera path and view directions in red", fontsize=9)
    ax = fig.add_subplot(2, 3, 2, projection="3d")
    ax.scatter(low[:, 0], low[:, 1], low[:, 2], c=low[:, 2], s=0.2, cmap="viridis")
    ax.view_init(elev=35, azim=-60)
    ax.set_title("all fragments fused in the world frame (no ceiling)", fontsize=9)
    frag0 = np.load(folder / "cloud_bin_0.npy")
    ax = fig.add_subplot(2, 3, 3)
    ax.scatter(frag0[:, 0], -frag0[:, 1], c=frag0[:, 2], s=0.3, cmap="turbo")
    ax.set_aspect("equal")
    ax.set_title(f"cloud_bin_0 seen from its camera ({len(frag0)} points, colour = depth)", fontsize=9)
    for col, bench in enumerate(("3DMatch", "3DLoMatch")):
        recs = [r for r in test if r["scene"] == scene] if test else []
        recs = [r for r in recs if (r["overlap"] >= 0.3) == (bench == "3DMatch")] or records[:1]
        r = recs[len(recs) // 2]
        ref = np.load(root / "data" / r["ref_path"])
        src = apply_transform(np.load(root / "data" / r["src_path"]).astype(np.float64), r["transform"])
        ax = fig.add_subplot(2, 3, 4 + col)
        for pts, c, name in ((ref, "tab:blue", "ref"), (src, "tab:orange", "src (GT-aligned)")):
            p = pts[:: max(1, len(pts) // 8000)]
            ax.scatter(p[:, 0], p[:, 2], s=0.3, c=c, label=name)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, ref camera frame)")
        ax.set_ylabel("z (depth, m)")
        ax.legend(markerscale=15, loc="upper right", fontsize=8)
        ax.set_title(f"{bench}-band pair ({r['ref_id']}, {r['src_id']}), overlap {r['overlap']:.2f}: bird's-eye",
                     fontsize=9)
    ax = fig.add_subplot(2, 3, 6)
    ax.hist([r["overlap"] for r in records], bins=np.asarray(OVERLAP_BINS), color="gray", edgecolor="k")
    ax.set_xlabel("overlap ratio")
    ax.set_title(f"{len(records)} {'test' if test else 'train'} pairs")
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png


def _read_poses(path: Path) -> np.ndarray:
    """poses.log of a generated scene: per fragment a line ``k`` and its 4x4 camera-to-world pose."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise ValueError(f"{path}: expected blocks of 5 lines (index, 4x4 pose), got {len(lines)} lines")
    return np.array([[[float(v) for v in lines[b + 1 + r]] for r in range(4)] for b in range(0, len(lines), 5)])
