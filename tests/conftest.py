"""Shared fixtures. Tests that need ../shared/data skip cleanly when it is absent."""

from __future__ import annotations

import os
import tempfile

# Two host devices so data-parallel tests can run on CPU; must be set before jax is imported.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# A persistent XLA cache shared by this run's processes (the training step takes a minute to compile on 2 cores;
# subprocess tests and repeated runs reuse it). Keyed by the program's hash, so it can never serve a stale one.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "gmonet_jax_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import pytest  # noqa: E402

from gmonet_jax.paths import shared_data_dir  # noqa: E402


@pytest.fixture(scope="session")
def shared_data():
    """Path to shared/data, or skip the test."""
    d = shared_data_dir()
    if d is None:
        pytest.skip("shared data folder not present (../shared/data); set GMONET_SHARED_DATA")
    return d


@pytest.fixture(scope="session")
def real_3dmatch(shared_data):
    d = shared_data / "3dmatch"
    if not d.is_dir():
        pytest.skip("shared/data/3dmatch not present")
    return d


@pytest.fixture(scope="session")
def tiny_synthetic_root(tmp_path_factory):
    """A tiny synthetic dataset in the 3DMatch layout (seconds to generate), shared by the training tests."""
    from gmonet_jax.data import synthetic as syn

    cfg = syn.SyntheticConfig(train_scenes=1, val_scenes=1, test_scenes=1, fragments_per_scene=8,
                              frames_per_fragment=2, image_width=64, image_height=48, max_pairs_per_band=6)
    return syn.generate_dataset(tmp_path_factory.mktemp("synthetic") / "tiny", cfg, progress=False)


@pytest.fixture(scope="session")
def compile_cache(tmp_path_factory):
    """Environment for subprocesses that share one persistent XLA compilation cache (saves recompiles)."""
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.mktemp("xla_cache")))
    return env


@pytest.fixture(scope="session")
def uninterrupted_workdir(tiny_synthetic_root, compile_cache, tmp_path_factory):
    """The workdir of tests.training_runs' run, uninterrupted, on 1 process x 2 CPU devices (read it, never write)."""
    from gmonet_jax import distributed
    from tests import training_runs as tr

    wd = tmp_path_factory.mktemp("uninterrupted") / "run"
    rc, _, err = tr.finish(tr.start_training(["--data-root", str(tiny_synthetic_root), "--workdir", str(wd)],
                                             distributed.host_device_env(compile_cache, 2)))
    assert rc == 0, err[-3000:]
    return wd


@pytest.fixture(scope="session")
def uninterrupted_run(uninterrupted_workdir):
    """The metrics rows of tests.training_runs' run, uninterrupted."""
    from tests import training_runs as tr

    rows = tr.metric_rows(uninterrupted_workdir)
    assert [(r["kind"], r["step"]) for r in rows] == [("train", 1), ("train", 2), ("train", 3), ("val", 3),
                                                      ("train", 4)]
    return rows

