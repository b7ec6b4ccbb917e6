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
