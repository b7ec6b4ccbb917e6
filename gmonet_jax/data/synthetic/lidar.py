"""Synthetic outdoor benchmark: procedural streets scanned by a spinning 64-beam LiDAR, in the KITTI layout.

The KITTI odometry scans cannot ship with the package, so this module builds a small stand-in that behaves like
it - ring-structured, range-limited, noisy LiDAR sweeps of streets, taken along a driven trajectory - and writes it
in the KITTI odometry layout so the *same* :class:`gmonet_jax.data.sources.KittiSource` (``layout="raw"``) reads
it::

    <root>/sequences/<NN>/velodyne/<FFFFFF>.bin   float32 records (x, y, z, intensity), velodyne frame
    <root>/sequences/<NN>/calib.txt               "Tr: ..." (velodyne -> cam0, 12 values, row-major 3x4)
    <root>/sequences/<NN>/times.txt               one time stamp (s) per frame
    <root>/poses/<NN>.txt                         one cam0 pose per frame (3x4 row-major, cam0 -> world;
                                                  world = the first frame's cam0 frame, as in KITTI)
    <root>/synthetic_lidar_info.json              generator version, config, split -> sequences, counts

Sequence numbers follow the KITTI split (train 00-05, val 06-07, test 08-10) so
``KittiSource(root, split, layout="raw", sequences=split_sequences(root)[split])`` (or :func:`kitti_source`)
gives the pairs. Only the scans that take part in a standard pair (:func:`kitti_standard_pairs`, the frame just
before the first one > 10 m away) are written unless ``SyntheticLidarConfig.write_all_frames`` is set: the source
never reads the others, and this keeps the cache 5-10x smaller.

Pipeline per sequence (numpy, vectorised; open3d only for ray casting):

1. :func:`build_street` - a gently curving street (centreline heading = a sum of slow sinusoids): ground plane,
   kerbs, building blocks with pilasters and cornices on both sides (random widths, setbacks, heights, alleys),
   street-light poles with arms, parked cars (body + cabin boxes), trees (trunk cylinder + crown sphere).
2. :func:`vehicle_trajectory` - the sensor drives in the right lane at ``frame_spacing`` m per frame (KITTI:
   10 Hz at ~36 km/h) with a slow lateral wander and sub-degree pitch/roll; sensor height 1.73 m.
3. :class:`SpinningLidar` - ``num_beams`` beams at evenly spaced elevations between ``elevation_max_deg`` and
   ``elevation_min_deg`` (HDL-64E: +2 to -24.8 deg), ``360 / azimuth_resolution_deg`` firings per sweep, one
   ``RaycastingScene.cast_rays`` call per sweep; returns outside [min_range, max_range] are dropped, plus random
   dropouts; Gaussian range noise along the ray; intensity = object reflectivity x incidence cosine.

Everything is deterministic from ``SyntheticLidarConfig.seed``: each sequence draws from its own
``np.random.SeedSequence((seed, sequence))``, and files carry no time stamps.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from gmonet_jax.data.sources import KittiSource, kitti_relative_transform, kitti_standard_pairs
from gmonet_jax.data.synthetic.cache import cache_base_dir, ensure_dataset, write_directory_atomically
from gmonet_jax.data.synthetic.config import DEFAULT_LIDAR_CONFIG, LidarConfig, SyntheticLidarConfig
from gmonet_jax.data.synthetic.mesh import RayCaster, TriangleSoup, box, cylinder, sphere
from gmonet_jax.geometry import inverse_transform

SYNTHETIC_LIDAR_VERSION = "v1"
INFO_FILE = "synthetic_lidar_info.json"
DEFAULT_CONFIG = DEFAULT_LIDAR_CONFIG

# Velodyne (x forward, y left, z up) -> cam0 (x right, y down, z forward): the axis permutation of the KITTI
# calibration with a KITTI-like lever arm (the real Tr adds sub-degree misalignments; they cancel in relative
# transforms, see kitti_relative_transform).
KITTI_TR = np.array([[0.0, -1.0, 0.0, 0.0],
                     [0.0, 0.0, -1.0, -0.08],
                     [1.0, 0.0, 0.0, -0.27],
                     [0.0, 0.0, 0.0, 1.0]])


def beam_elevations(lidar: LidarConfig) -> np.ndarray:
    """(num_beams,) beam elevations in degrees, top beam first."""
    return np.linspace(lidar.elevation_max_deg, lidar.elevation_min_deg, lidar.num_beams)


def firing_azimuths(lidar: LidarConfig) -> np.ndarray:
    """(A,) firing azimuths in degrees over one full turn, A = round(360 / azimuth_resolution_deg)."""
    n = max(1, int(round(360.0 / lidar.azimuth_resolution_deg)))
    return np.arange(n) * (360.0 / n)


# ---------------------------------------------------------------------------------------------------------
# Street construction
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreetScene:
    """A procedural street: triangle soup with one object id per triangle (world frame, z up, ground z = 0).

    vertices (V, 3) float64, faces (F, 3) int64, face_object (F,) int64, reflectivity (O,) float64 in [0, 1],
    centerline (S, 2) xy samples every ``centerline_step`` m of arc length starting at arc length ``s0``,
    heading (S,) radians.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    reflectivity: np.ndarray
    centerline: np.ndarray
    heading: np.ndarray
    s0: float
    centerline_step: float

    def frame_at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Centreline position (..., 2) and heading (...) at arc length(s) ``s`` (linear interpolation)."""
        u = (np.asarray(s, np.float64) - self.s0) / self.centerline_step
        grid = np.arange(len(self.heading))
        xy = np.stack([np.interp(u, grid, self.centerline[:, 0]), np.interp(u, grid, self.centerline[:, 1])], -1)
        return xy, np.interp(u, grid, self.heading)

    def place(self, s: float, lateral: float) -> tuple[np.ndarray, float]:
        """World xy of the point ``lateral`` m left of the centreline at arc length ``s``, and the heading there."""
        xy, th = self.frame_at(s)
        return xy + lateral * np.array([-np.sin(th), np.cos(th)]), float(th)


class _Objects:
    """A TriangleSoup plus a reflectivity per object."""

    def __init__(self):
        self.soup = TriangleSoup()
        self.refl: list[float] = []

    def add(self, parts, yaw, offset, refl):
        self.soup.add(parts, yaw=yaw, offset=offset)
        self.refl.append(float(refl))


def _centerline(rng: np.random.Generator, s0: float, length: float, step: float):
    s = s0 + np.arange(int(np.ceil(length / step)) + 1) * step
    k = 3
    amp = rng.uniform(0.05, 0.25, k) * rng.choice([-1, 1], k)  # rad
    lam = rng.uniform(120.0, 400.0, k)
    phase = rng.uniform(0, 2 * np.pi, k)
    heading = (amp[:, None] * np.sin(2 * np.pi * s[None] / lam[:, None] + phase[:, None])).sum(0)
    d = np.stack([np.cos(heading), np.sin(heading)], -1) * step
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(d[:-1], 0)])
    xy -= np.interp(0.0, s, xy[:, 0]), np.interp(0.0, s, xy[:, 1])
    return xy, heading


def _building(rng, w, d, h):
    """A block (local frame: facade on y = 0 facing -y, depth into +y) with pilasters and a cornice."""
    parts = [box((-w / 2, 0.0, 0.0), (w / 2, d, h))]
    n = int(w // rng.uniform(3.0, 6.0))
    if n >= 2 and rng.random() < 0.8:
        pw, pd = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.5)
        for x in np.linspace(-w / 2 + pw / 2, w / 2 - pw / 2, n + 1):
            parts.append(box((x - pw / 2, -pd, 0.0), (x + pw / 2, 0.0, h)))
    if rng.random() < 0.7:
        parts.append(box((-w / 2, -0.6, h - 0.5), (w / 2, 0.0, h - 0.1)))  # cornice
    if rng.random() < 0.4:
        ah = rng.uniform(2.6, 3.4)
        parts.append(box((-w / 2 + 0.5, -1.8, ah), (w / 2 - 0.5, 0.0, ah + 0.15)))  # shop awning
    return parts


def _car(rng):
    length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9)
    body_h = rng.uniform(0.75, 1.0)
    cab_l = length * rng.uniform(0.45, 0.6)
    cab_x = rng.uniform(-0.4, 0.1)
    return [box((-length / 2, -width / 2, 0.25), (length / 2, width / 2, 0.25 + body_h)),
            box((cab_x - cab_l / 2, -width / 2 + 0.08, 0.25 + body_h),
                 (cab_x + cab_l / 2, width / 2 - 0.08, 0.25 + body_h + rng.uniform(0.45, 0.6)))]


def build_street(rng: np.random.Generator, length: float, road_half_width: float = 5.0) -> StreetScene:
    """A street covering arc lengths [-100, length + 100] m (the sensor's reach beyond the driven part)."""
    margin, step = 100.0, 1.0
    s0 = -margin
    xy, heading = _centerline(rng, s0, length + 2 * margin, step)
    scene = StreetScene(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros(0), xy,
                        heading, s0, step)
    objs = _Objects()
    lo, hi = xy.min(0) - 150.0, xy.max(0) + 150.0
    objs.add([box((lo[0], lo[1], -1.0), (hi[0], hi[1], 0.0))], 0.0, (0, 0, 0), rng.uniform(0.1, 0.2))  # ground
    s_end = s0 + (len(heading) - 1) * step
    sidewalk = rng.uniform(2.5, 4.0)
    for side in (-1.0, 1.0):  # -1: right, +1: left of the driving direction
        # kerbs: 8 m segments along the curve, 15 cm high
        for s in np.arange(s0, s_end - 8.0, 8.0):
            (px, py), th = scene.place(s + 4.0, side * (road_half_width + sidewalk / 2))
            objs.add([box((-4.05, -sidewalk / 2, 0.0), (4.05, sidewalk / 2, 0.15))], th, (px, py, 0.0), 0.25)
        # front row: building blocks, gaps (side streets, driveways) and open lots (parking, lawns, hedges)
        s = s0 + rng.uniform(0, 10)
        while s < s_end - 5:
            kind = rng.choice(3, p=(0.55, 0.2, 0.25))
            if kind == 1:
                s += rng.uniform(5.0, 20.0)
                continue
            if kind == 2:
                lot = rng.uniform(15.0, 45.0)
                for _ in range(rng.integers(0, 4)):  # hedges / low walls parallel to the street
                    hl = rng.uniform(4.0, min(lot, 20.0))
                    (px, py), th = scene.place(s + rng.uniform(0, lot - hl) + hl / 2,
                                               side * (road_half_width + sidewalk + rng.uniform(1.0, 20.0)))
                    objs.add([box((-hl / 2, -0.4, 0.0), (hl / 2, 0.4, rng.uniform(0.6, 1.8)))], th,
                             (px, py, 0.0), rng.uniform(0.2, 0.5))
                for _ in range(rng.integers(0, 6)):  # parked cars at random angles
                    (px, py), th = scene.place(s + rng.uniform(0, lot),
                                               side * (road_half_width + sidewalk + rng.uniform(3.0, 25.0)))
                    objs.add(_car(rng), th + rng.uniform(-np.pi, np.pi), (px, py, 0.0), rng.uniform(0.3, 0.95))
                s += lot
                continue
            w = rng.uniform(8.0, 28.0)
            setback = road_half_width + sidewalk + rng.uniform(0.3, 12.0)
            (px, py), th = scene.place(s + w / 2, side * setback)
            yaw = th + np.pi if side < 0 else th  # local +y (depth) points away from the street
            objs.add(_building(rng, w, rng.uniform(8.0, 16.0), rng.uniform(4.0, 20.0)), yaw, (px, py, 0.0),
                     rng.uniform(0.2, 0.6))
            s += w + rng.uniform(0.0, 3.0)
        # back row, seen through gaps and over low blocks
        s = s0 + rng.uniform(0, 20)
        while s < s_end - 5:
            w = rng.uniform(10.0, 40.0)
            (px, py), th = scene.place(s + w / 2, side * rng.uniform(35.0, 70.0))
            objs.add([box((-w / 2, 0.0, 0.0), (w / 2, rng.uniform(8.0, 20.0), rng.uniform(6.0, 30.0)))],
                     th + np.pi if side < 0 else th, (px, py, 0.0), rng.uniform(0.2, 0.6))
            s += w + rng.uniform(5.0, 30.0)
        # street lights
        s = s0 + rng.uniform(0, 20)
        while s < s_end:
            (px, py), th = scene.place(s, side * (road_half_width + 0.5))
            h = rng.uniform(6.0, 8.5)
            arm = [box((-0.06, 0.0, h - 0.15), (0.06, 1.8, h))]
            objs.add([cylinder((0.0, 0.0), 0.0, rng.uniform(0.08, 0.14), h, segments=10), *arm],
                     th + (np.pi if side > 0 else 0.0), (px, py, 0.0), rng.uniform(0.5, 0.9))
            s += rng.uniform(18.0, 35.0)
        # trees on the sidewalk
        s = s0 + rng.uniform(0, 15)
        while s < s_end:
            if rng.random() < 0.6:
                (px, py), th = scene.place(s, side * (road_half_width + sidewalk * rng.uniform(0.5, 0.8)))
                th_ = rng.uniform(2.0, 3.5)
                r = rng.uniform(1.2, 2.8)
                objs.add([cylinder((0.0, 0.0), 0.0, rng.uniform(0.12, 0.25), th_ + 0.5 * r, segments=10),
                          sphere((0.0, 0.0, th_ + 0.8 * r), r)], 0.0, (px, py, 0.0), rng.uniform(0.3, 0.5))
            s += rng.uniform(8.0, 20.0)
        # parked cars: runs along the kerb with gaps
        s = s0 + rng.uniform(0, 10)
        while s < s_end:
            if rng.random() < 0.35:
                s += rng.uniform(5.0, 25.0)
                continue
            (px, py), th = scene.place(s, side * (road_half_width - 1.05))
            objs.add(_car(rng), th + rng.normal(0, 0.03) + (np.pi if rng.random() < 0.5 else 0.0), (px, py, 0.0),
                     rng.uniform(0.3, 0.95))
            s += rng.uniform(5.2, 7.5)
    v, f, fo, _ = objs.soup.arrays()
    return dataclasses.replace(scene, vertices=v, faces=f, face_object=fo, reflectivity=np.asarray(objs.refl))


def _rot_zyx(yaw, pitch, roll) -> np.ndarray:
    """(..., 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack([np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
                     np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
                     np.stack([-sp, cp * sr, cp * cr], -1)], -2)


def vehicle_trajectory(rng: np.random.Generator, street: StreetScene, length: float, spacing: float,
                       lane_offset: float, sensor_height: float) -> np.ndarray:
    """(F, 4, 4) velodyne -> world poses, one every ~``spacing`` m of arc length over [0, length]."""
    n = int(length // spacing) + 1
    s = np.cumsum(np.concatenate([[0.0], spacing * (1 + 0.05 * rng.standard_normal(n - 1))]))
    s = np.clip(s, 0.0, None)
    xy, heading = street.frame_at(s)
    t = s / max(length, 1.0)
    wander = 0.4 * np.sin(2 * np.pi * (rng.uniform(1, 3) * t + rng.uniform(0, 1)))  # m, lane keeping
    lateral = -lane_offset + wander
    xy = xy + lateral[:, None] * np.stack([-np.sin(heading), np.cos(heading)], -1)
    # yaw follows the path (lane changes add a little)
    yaw = heading + np.gradient(lateral, s, edge_order=1) + np.radians(0.3) * rng.standard_normal(n)
    pitch = np.radians(0.5) * np.sin(2 * np.pi * (rng.uniform(2, 5) * t + rng.uniform(0, 1)))
    roll = np.radians(0.5) * np.sin(2 * np.pi * (rng.uniform(2, 5) * t + rng.uniform(0, 1)))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = _rot_zyx(yaw, pitch, roll)
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = sensor_height
    return poses


# ---------------------------------------------------------------------------------------------------------
# The sensor
# ---------------------------------------------------------------------------------------------------------


class SpinningLidar:
    """A spinning multi-beam LiDAR over one scene (ray casting through
    :class:`~gmonet_jax.data.synthetic.mesh.RayCaster`)."""

    def __init__(self, scene: StreetScene, cfg: LidarConfig):
        self.scene, self.cfg = scene, cfg
        self._caster = RayCaster(scene.vertices, scene.faces)
        el = np.radians(beam_elevations(cfg))[:, None]  # (B, 1)
        az = np.radians(firing_azimuths(cfg))[None, :]  # (1, A)
        self.dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                              np.broadcast_to(np.sin(el), (el.shape[0], az.shape[1]))], -1).reshape(-1, 3)  # (B*A, 3)

    def scan(self, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One sweep from ``pose`` (velodyne -> world): (N, 4) float32 x, y, z, intensity in the sensor frame."""
        cfg = self.cfg
        dirs_w = self.dirs @ pose[:3, :3].T  # (R, 3)
        rays = np.concatenate([np.broadcast_to(pose[:3, 3], dirs_w.shape), dirs_w], 1).astype(np.float32)
        hit = self._caster.cast(rays)
        t = hit["t_hit"].astype(np.float64)  # unit directions: t is the range
        finite = np.isfinite(t)
        r = np.where(finite, t, 0.0) + cfg.range_noise * rng.standard_normal(len(t))
        keep = finite & (r >= cfg.min_range) & (r <= cfg.max_range) & (rng.random(len(t)) >= cfg.dropout)
        prim = hit["primitive_ids"][keep].astype(np.int64)
        normals = hit["primitive_normals"][keep].astype(np.float64)
        cos_inc = np.abs((normals * dirs_w[keep]).sum(-1))
        refl = self.scene.reflectivity[self.scene.face_object[prim]]
        intensity = np.clip(refl * (0.25 + 0.75 * cos_inc) * np.exp(-r[keep] / 150.0), 0.0, 0.99)
        pts = self.dirs[keep] * r[keep, None]
        return np.concatenate([pts, intensity[:, None]], 1).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------
# Sequences and the dataset
# ---------------------------------------------------------------------------------------------------------


def cam0_poses(velo_poses: np.ndarray, tr: np.ndarray = KITTI_TR) -> np.ndarray:
    """KITTI ground truth from velodyne -> world poses: cam0 -> world' poses, world' = the first cam0 frame.

    P_k = inv(W_0 inv(Tr)) W_k inv(Tr), so that kitti_relative_transform(P_s, P_r, Tr) = inv(W_r) W_s.
    """
    cam = velo_poses @ inverse_transform(tr)
    return inverse_transform(cam[0])[None] @ cam


def _fmt_pose(p: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in p[:3, :4].reshape(-1)) + "\n"


def sequence_trajectory(cfg: SyntheticLidarConfig, sequence: int) -> tuple[StreetScene, np.ndarray]:
    """The street of ``sequence`` and the (F, 4, 4) velodyne -> world poses driven through it."""
    rng = np.random.default_rng(np.random.SeedSequence((cfg.seed, sequence)))
    street_rng, traj_rng = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(2))
    street = build_street(street_rng, cfg.sequence_length, cfg.road_half_width)
    velo = vehicle_trajectory(traj_rng, street, cfg.sequence_length, cfg.frame_spacing, cfg.lane_offset,
                              cfg.lidar.sensor_height)
    return street, velo


def _frames_to_write(cfg: SyntheticLidarConfig, num_frames: int, pairs) -> list[int]:
    return list(range(num_frames)) if cfg.write_all_frames else sorted({f for p in pairs for f in p})


def generate_sequence(cfg: SyntheticLidarConfig, sequence: int, *, progress_bar=None) -> dict[str, Any]:
    """Build and scan one sequence. Returns {street, velo_poses (F, 4, 4), poses (F, 4, 4) cam0, pairs [(src,
    ref)], frames (sorted frame ids written), scans {frame: (N, 4) float32}}."""
    street, velo = sequence_trajectory(cfg, sequence)
    poses = cam0_poses(velo)
    pairs = kitti_standard_pairs(poses)
    frames = _frames_to_write(cfg, len(poses), pairs)
    lidar = SpinningLidar(street, cfg.lidar)
    scans = {}
    for f in frames:
        # one generator per frame: a frame's scan does not depend on which other frames are written
        scans[f] = lidar.scan(velo[f], np.random.default_rng(np.random.SeedSequence((cfg.seed, sequence, f))))
        if progress_bar is not None:
            progress_bar.update(1)
    return {"street": street, "velo_poses": velo, "poses": poses, "pairs": pairs, "frames": frames,
            "scans": scans}


def count_frames(cfg: SyntheticLidarConfig) -> int:
    """Scans :func:`generate_dataset` will write (for progress bars); computes the trajectories only."""
    n = 0
    for seqs in cfg.splits().values():
        for seq in seqs:
            _, velo = sequence_trajectory(cfg, seq)
            n += len(_frames_to_write(cfg, len(velo), kitti_standard_pairs(cam0_poses(velo))))
    return n


def _write_sequence(root: Path, seq: int, out: dict[str, Any]) -> dict[str, Any]:
    seq_dir = root / "sequences" / f"{seq:02d}"
    (seq_dir / "velodyne").mkdir(parents=True, exist_ok=True)
    for f, scan in out["scans"].items():
        np.ascontiguousarray(scan, np.float32).tofile(seq_dir / "velodyne" / f"{f:06d}.bin")
    (seq_dir / "calib.txt").write_text("Tr: " + _fmt_pose(KITTI_TR))
    n = len(out["poses"])
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(n)))
    (root / "poses").mkdir(exist_ok=True)
    (root / "poses" / f"{seq:02d}.txt").write_text("".join(_fmt_pose(p) for p in out["poses"]))
    dist = [float(np.linalg.norm(out["poses"][s, :3, 3] - out["poses"][r, :3, 3])) for s, r in out["pairs"]]
    return {"frames": n, "scans_written": len(out["scans"]), "pairs": len(out["pairs"]),
            "points_per_scan": [int(len(s)) for s in out["scans"].values()],
            "pair_distance_m": [round(d, 3) for d in dist], "triangles": int(len(out["street"].faces))}


def generate_dataset(out: str | Path, cfg: SyntheticLidarConfig = DEFAULT_CONFIG, *, progress: bool = True) -> Path:
    """Generate the dataset described by ``cfg`` into the new directory ``out`` (atomically) and return it.

    Files go to a temporary sibling directory renamed to ``out`` at the end, so an interrupted run never leaves a
    partial dataset. Raises FileExistsError when ``out`` already exists.
    """
    if not isinstance(cfg, SyntheticLidarConfig):
        raise TypeError(f"cfg must be a SyntheticLidarConfig, got {type(cfg).__name__}")
    return write_directory_atomically(out, lambda tmp: _generate_into(tmp, cfg, progress))


def _generate_into(root: Path, cfg: SyntheticLidarConfig, progress: bool) -> None:
    bar = tqdm(total=count_frames(cfg), desc="synthetic KITTI scans", unit="scan", disable=not progress)
    stats: dict[str, Any] = {}
    try:
        for split, seqs in cfg.splits().items():
            for seq in seqs:
                bar.set_postfix_str(f"{split} seq {seq:02d}")
                out = generate_sequence(cfg, seq, progress_bar=bar)
                stats[f"{seq:02d}"] = {"split": split, **_write_sequence(root, seq, out)}
    finally:
        bar.close()
    # the module's name before it moved into the package: existing datasets (and their bytes) keep it
    info = {"generator": "gmonet_jax.data.synthetic_lidar", "version": SYNTHETIC_LIDAR_VERSION,
            "config": cfg.to_dict(), "splits": {k: list(v) for k, v in cfg.splits().items()},
            "pairs": {s: sum(stats[f"{q:02d}"]["pairs"] for q in seqs) for s, seqs in cfg.splits().items()},
            "sequences": stats}
    (root / INFO_FILE).write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")


def default_cache_dir(seed: int = 0) -> Path:
    """``$GMONET_CACHE/synthetic_kitti-v1-seed<seed>`` (default base: ``~/.cache/gmonet_jax``)."""
    return cache_base_dir() / f"synthetic_kitti-{SYNTHETIC_LIDAR_VERSION}-seed{seed}"


def is_complete(root: str | Path) -> bool:
    """True when ``root`` holds a finished synthetic LiDAR dataset (its info file is written last)."""
    return (Path(root) / INFO_FILE).is_file()


def ensure_default_dataset(root: Path | None = None, *, seed: int = 0, progress: bool = True) -> Path:
    """Return the root of the default synthetic LiDAR dataset, generating it first when it is absent.

    A directory that exists but is not a finished dataset raises FileExistsError instead of being overwritten.
    """
    root = default_cache_dir(seed) if root is None else Path(root)
    return ensure_dataset(root, is_complete,
                          lambda: generate_dataset(root, DEFAULT_CONFIG.replace(seed=seed), progress=progress),
                          "synthetic LiDAR dataset", INFO_FILE)


def read_info(root: str | Path) -> dict[str, Any]:
    path = Path(root) / INFO_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a synthetic LiDAR dataset (generate one with "
                                "python -m experiments.make_synthetic_kitti)")
    return json.loads(path.read_text())


def split_sequences(root: str | Path) -> dict[str, tuple[int, ...]]:
    """{split: sequence numbers} of a generated dataset."""
    return {k: tuple(int(s) for s in v) for k, v in read_info(root)["splits"].items()}


def kitti_source(root: str | Path, split: str, voxel_size: float | None = 0.3) -> KittiSource:
    """The generated split read through the real KITTI reader (``layout="raw"``)."""
    seqs = split_sequences(root)
    if split not in seqs:
        raise ValueError(f"unknown split {split!r}; choose one of {tuple(seqs)}")
    return KittiSource(root, split=split, layout="raw", voxel_size=voxel_size, sequences=seqs[split])


def relative_transform_from_velo(velo_poses: np.ndarray, src: int, ref: int) -> np.ndarray:
    """Ground truth src -> ref straight from the velodyne poses (a check of the written KITTI poses)."""
    return inverse_transform(velo_poses[ref]) @ velo_poses[src]


__all__ = [
    "DEFAULT_CONFIG", "KITTI_TR", "LidarConfig", "SpinningLidar", "StreetScene", "SyntheticLidarConfig",
    "beam_elevations", "build_street", "cam0_poses", "default_cache_dir", "ensure_default_dataset", "generate_dataset",
    "firing_azimuths", "generate_sequence", "is_complete", "kitti_relative_transform", "kitti_source", "read_info",
    "split_sequences", "vehicle_trajectory",
]
