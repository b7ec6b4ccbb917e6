"""The virtual depth camera: a hand-held-like trajectory around a room (:func:`camera_trajectory`), noisy depth
frames ray cast from it (:class:`Renderer`) and the 3DMatch voxel reduction (:func:`voxel_first_point`)."""

from __future__ import annotations

import numpy as np

from gmonet_jax.data.synthetic.config import SyntheticConfig
from gmonet_jax.data.synthetic.mesh import RayCaster
from gmonet_jax.data.synthetic.scene import Scene
from gmonet_jax.geometry import inverse_transform


def camera_pose(position, yaw, pitch, roll) -> np.ndarray:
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
    return np.stack([camera_pose(p, a, b, c) for p, a, b, c in zip(pos, yaw, pitch, roll, strict=True)])


class Renderer:
    """Depth camera over one scene (ray casting through :class:`~gmonet_jax.data.synthetic.mesh.RayCaster`)."""

    def __init__(self, scene: Scene, cfg: SyntheticConfig):
        self.scene = scene
        self.cfg = cfg
        self._caster = RayCaster(scene.vertices, scene.faces)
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
        hit = self._caster.cast(rays)
        depth = hit["t_hit"].reshape(p, n).astype(np.float64)
        normals = hit["primitive_normals"].reshape(p, n, 3).astype(np.float64)
        prim = hit["primitive_ids"].reshape(p, n).astype(np.int64)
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

