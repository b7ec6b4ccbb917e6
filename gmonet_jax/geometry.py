"""SE(3) helpers on the host (numpy): apply, invert, compose, random rotations, errors, quaternions.

Convention everywhere in gmonet_jax: a 4x4 ``transform`` maps *src* into the *ref* frame,
``ref ~= src @ R.T + t``.
"""

from __future__ import annotations

import numpy as np


def apply_transform(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (N, 3) points ``points @ R.T + t`` (dtype of ``points`` kept)."""
    rot = transform[:3, :3].astype(points.dtype, copy=False)
    trans = transform[:3, 3].astype(points.dtype, copy=False)
    return points @ rot.T + trans


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) float64 transform."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = np.asarray(translation).reshape(3)
    return t


def inverse_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses R^T, not a general inverse)."""
    rot = transform[:3, :3]
    out = np.eye(4, dtype=transform.dtype)
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ transform[:3, 3]
    return out


def check_rigid(transform: np.ndarray, name: str = "transform", atol: float = 1e-3) -> np.ndarray:
    """Validate a rigid 4x4 transform; raises ValueError naming ``name`` and what is wrong."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: contains NaN or Inf")
    rot = t[:3, :3]
    if not np.allclose(t[3], [0, 0, 0, 1], atol=atol):
        raise ValueError(f"{name}: last row is {t[3].tolist()}, expected [0, 0, 0, 1]")
    ortho = np.abs(rot.T @ rot - np.eye(3)).max()
    if ortho > atol:
        raise ValueError(f"{name}: rotation part is not orthonormal (max |R^T R - I| = {ortho:.2e})")
    det = np.linalg.det(rot)
    if det < 0:
        raise ValueError(f"{name}: rotation part is a reflection (det = {det:.3f})")
    return t


def euler_zyx_to_rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation from Euler angles (z, y, x) in radians: R = Rz(a) @ Ry(b) @ Rx(c)."""
    a, b, c = angles
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


def random_rotation(rng: np.random.Generator, max_angle: float = 2 * np.pi) -> np.ndarray:
    """Reference augmentation: Euler zyx angles each U[0, max_angle) (full range by default)."""
    return euler_zyx_to_rotation(rng.uniform(0.0, max_angle, size=3))


def axis_angle_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) about ``axis`` (any length > 0), Rodrigues' formula."""
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx @ kx


#: the rotation groups :func:`rotation_group` builds: order -> generators (the octahedron's 4- and 3-fold axes,
#: the icosahedron's 5- and 3-fold axes)
_GOLDEN = (1.0 + 5.0**0.5) / 2.0
_GROUP_GENERATORS = {
    1: (),
    24: (((0.0, 0.0, 1.0), np.pi / 2), ((1.0, 1.0, 1.0), 2 * np.pi / 3)),
    60: (((0.0, 1.0, _GOLDEN), 2 * np.pi / 5), ((1.0, 1.0, 1.0), 2 * np.pi / 3)),
}
ROTATION_GROUP_ORDERS = tuple(_GROUP_GENERATORS)


def rotation_group(order: int) -> np.ndarray:
    """(order, 3, 3) float64: the finite rotation group of that order - 1 (the identity), 24 (the cube's
    rotations: every rotation lies within 62.8 degrees of one) or 60 (the icosahedron's: within 44.5 degrees);
    the identity first, the rest in a fixed order."""
    if order not in _GROUP_GENERATORS:
        raise ValueError(f"rotation group order must be one of {list(ROTATION_GROUP_ORDERS)}, got {order}")
    gens = [axis_angle_rotation(np.asarray(a), t) for a, t in _GROUP_GENERATORS[order]]
    group, frontier = [np.eye(3)], [np.eye(3)]
    while frontier and len(group) <= order:  # closure under the generators, breadth first (a fixed order)
        new = []
        for g in frontier:
            for h in gens:
                m = h @ g
                if min(np.abs(m - e).max() for e in group + new) > 1e-6:
                    new.append(m)
        group += new
        frontier = new
    if len(group) != order:  # a wrong generator table: never silently a different set
        raise AssertionError(f"the generators closed to {len(group)} rotations, not {order}")
    return np.stack(group)


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def relative_rotation_error(r_est: np.ndarray, r_gt: np.ndarray) -> float:
    """RRE in degrees: arccos((trace(R_est^T R_gt) - 1) / 2)."""
    cos = (np.trace(r_est.T @ r_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def relative_translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """RTE in the unit of the translations: ||t_gt - t_est||."""
    return float(np.linalg.norm(np.asarray(t_gt) - np.asarray(t_est)))
