"""``gmonet_jax.register``'s arguments are checked up front by one table (gmonet_jax.arguments), the same rules as
the ``register`` command's options; malformed clouds get messages that name the cause."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

import gmonet_jax
from gmonet_jax import api
from gmonet_jax.arguments import REGISTER_RULES, argparse_type, check_register_arguments
from gmonet_jax.errors import InputError
from tests.registration.conftest import make_pair


@pytest.fixture(scope="module")
def clouds():
    src, ref, _ = make_pair(0, n=1200)
    return src, ref


@pytest.mark.parametrize("kwargs, needle", [
    (dict(voxel=0), "voxel must be > 0, got 0"),
    (dict(voxel=-1), "voxel must be > 0, got -1"),
    (dict(voxel=float("nan")), "voxel must be a finite number"),
    (dict(iterations=1e3), "iterations must be an integer, got float 1000.0"),
    (dict(iterations=0), "iterations must be >= 1"),
    (dict(distance=float("nan")), "distance must be a finite number"),
    (dict(distance=0.0), "distance must be > 0"),
    (dict(ransac_n=1), "ransac_n must be >= 3, got 1"),
    (dict(samples=0), "samples must be >= 1"),
    (dict(samples=2.5), "samples must be an integer"),
    (dict(min_fitness=1.5), "min_fitness must be <= 1"),
    (dict(min_inlier_ratio=-0.1), "min_inlier_ratio must be >= 0"),
    (dict(min_inliers=0), "min_inliers must be >= 1"),
    (dict(seed=-1), "seed must be >= 0"),
    (dict(icp="yes"), "icp must be True or False"),
    (dict(estimator="icp"), "estimator must be 'ransac' or 'lgr'"),
    (dict(preset="nope"), "unknown preset 'nope'"),
])
def test_register_refuses_bad_arguments_before_any_work(clouds, monkeypatch, kwargs, needle):
    def no_work(*_a, **_k):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(api, "_features", no_work)
    monkeypatch.setattr(api, "as_points", no_work)
    with pytest.raises(InputError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        gmonet_jax.register(*clouds, **kwargs)


def test_numpy_integers_and_none_are_accepted():
    check_register_arguments(dict(voxel=np.float32(0.05), iterations=np.int64(100), samples=None, seed=np.int32(3)))


@pytest.mark.parametrize("name, good, bad", [("voxel", "0.05", "0"), ("iterations", "10", "1e3"),
                                             ("ransac_n", "3", "2"), ("min_fitness", "0.5", "2")])
def test_the_command_line_uses_the_same_rules(name, good, bad):
    parse = argparse_type(name)
    assert parse(good) == (int if REGISTER_RULES[name].kind == "int" else float)(good)
    with pytest.raises(argparse.ArgumentTypeError):
        parse(bad)


def test_a_transposed_cloud_is_named_as_such(clouds):
    src, ref = clouds
    with pytest.raises(InputError, match=r"source: got shape \(3, 1200\), which looks transposed.*source\.T"):
        gmonet_jax.register(src.T, ref)


def test_a_ragged_list_is_one_clear_error(clouds):
    with pytest.raises(InputError, match="target: not an \\(N, 3\\) array - its rows have different lengths"):
        gmonet_jax.register(clouds[0], [[0.0, 0.0, 0.0], [1.0, 2.0]] * 10)


def test_api_messages_do_not_name_command_line_flags(monkeypatch):
    """A too-coarse FPFH voxel leaves < 3 points: the message speaks of the voxel, not of --fpfh-voxel."""
    from gmonet_jax.registration.fpfh import compute_fpfh

    pts = np.random.default_rng(0).uniform(0, 1, (200, 3)).astype(np.float32)
    with pytest.raises(ValueError) as e:
        compute_fpfh(pts, 5.0, name="source")
    assert "--" not in str(e.value) and "voxel" in str(e.value)
    from gmonet_jax.registration.units import voxel_problems

    assert all("--" not in m for m in voxel_problems(pts * 1000.0, 0.025, "source"))
