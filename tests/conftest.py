"""Shared fixtures. Tests that need ../shared/data skip cleanly when it is absent."""

from __future__ import annotations

import os

# Two host devices so data-parallel tests can run on CPU; must be set before jax is imported.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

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
