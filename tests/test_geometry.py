"""Geometry: SE(3) helpers on the host."""

import numpy as np
import pytest

from gmonet_jax import geometry


def test_quaternion_matches_rotation():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r = geometry.random_rotation(rng)
        w, x, y, z = geometry.rotation_to_quaternion(r)
        # Rebuild R from the quaternion (independent formula) and compare.
        rebuilt = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
        np.testing.assert_allclose(rebuilt, r, atol=1e-10)


def test_inverse_and_errors():
    rng = np.random.default_rng(1)
    t = geometry.make_transform(geometry.random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(geometry.inverse_transform(t) @ t, np.eye(4), atol=1e-12)
    assert geometry.relative_rotation_error(t[:3, :3], t[:3, :3]) == pytest.approx(0.0, abs=1e-5)
    rz = geometry.euler_zyx_to_rotation(np.array([np.radians(10.0), 0, 0]))
    assert geometry.relative_rotation_error(rz, np.eye(3)) == pytest.approx(10.0, abs=1e-9)


@pytest.mark.parametrize("bad,msg", [
    (np.eye(3), "shape"),
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([1.0, 1.0, 2.0, 1.0]), "orthonormal"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
])
def test_check_rigid_rejects(bad, msg):
    with pytest.raises(ValueError, match=msg):
        geometry.check_rigid(bad, name="T")


@pytest.mark.parametrize("order,radius", [(24, 62.8), (60, 44.5)])
def test_rotation_group_is_a_group_that_covers_so3(order, radius):
    g = geometry.rotation_group(order)
    assert g.shape == (order, 3, 3)
    np.testing.assert_allclose(g[0], np.eye(3))
    np.testing.assert_allclose(g @ g.transpose(0, 2, 1), np.broadcast_to(np.eye(3), g.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(g), 1.0, atol=1e-9)
    distinct = {tuple(np.round(m, 6).ravel() + 0.0) for m in g}
    assert len(distinct) == order
    for a in g[:: max(1, order // 8)]:  # closed under products (a sample of them)
        for b in g:
            assert np.abs(g - a @ b).reshape(order, -1).max(axis=1).min() < 1e-6
    # every rotation lies within the group's covering radius of an element (random rotations as the oracle)
    from scipy.spatial.transform import Rotation

    samples = Rotation.random(2000, random_state=0).as_matrix()
    cos = (np.einsum("kij,sij->sk", g, samples) - 1.0) / 2.0  # trace(g^T R) per pair
    nearest = np.degrees(np.arccos(np.clip(cos.max(axis=1), -1.0, 1.0)))
    assert nearest.max() <= radius and nearest.max() > radius - 8.0
    np.testing.assert_array_equal(geometry.rotation_group(order), g)  # deterministic


def test_rotation_group_orders():
    np.testing.assert_array_equal(geometry.rotation_group(1), np.eye(3)[None])
    with pytest.raises(ValueError, match="must be one of"):
        geometry.rotation_group(12)
