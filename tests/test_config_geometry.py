import dataclasses

import numpy as np
import pytest

from gmonet_jax import geometry
from gmonet_jax.config import PRESETS, get_config


def test_presets_are_hashable_and_replaceable():
    for name in PRESETS:
        cfg = get_config(name)
        hash(cfg)  # usable as a jit static argument
        assert cfg.replace(name="x").name == "x"
        assert dataclasses.is_dataclass(cfg.model)


def test_every_training_preset_uses_the_training_solver_temperature():
    """All presets (the package's and the commands' local ones) train PGMO / FGMO at the documented temperature,
    not at the standalone solvers' accurate-but-sharp defaults (docs/interpretation.md)."""
    from experiments.train_kitti import LOCAL_PRESETS
    from gmonet_jax.config import TRAIN_FGMO_EPSILON, TRAIN_PGMO_EPSILON, FGMOConfig, PGMOConfig

    for name, make in {**PRESETS, **LOCAL_PRESETS}.items():
        cfg = make()
        assert cfg.pgmo.epsilon == TRAIN_PGMO_EPSILON and cfg.fgmo.epsilon == TRAIN_FGMO_EPSILON, name
    assert PGMOConfig().epsilon != TRAIN_PGMO_EPSILON and FGMOConfig().epsilon != TRAIN_FGMO_EPSILON


def test_unknown_preset_names_choices():
    with pytest.raises(ValueError, match="cpu_demo"):
        get_config("nope")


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
