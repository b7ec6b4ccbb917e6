"""The shared reference fixtures (``../shared/reference/*``): tests that need one skip cleanly without it."""

from __future__ import annotations

from pathlib import Path

import pytest

from gmonet_jax.paths import shared_data_dir

FIXTURES = ("geotransformer_3dmatch_small", "geotransformer_kitti_small")


def reference_folder(name: str) -> Path:
    """The shared reference folder ``name``; skips the test when it is absent."""
    shared = shared_data_dir()
    folder = shared.parent / "reference" / name if shared is not None else None
    if folder is None or not (folder / "snapshot.pth.tar").is_file():
        pytest.skip(f"shared reference fixture {name} not present")
    return folder


def fixture_copy(tmp_path: Path, name: str) -> Path:
    """The reference folder's four required files (links, nothing is written into ../shared), no state_dict.npz."""
    folder = reference_folder(name)
    for f in ("snapshot.pth.tar", "inputs.npz", "taps.npz", "meta.json"):
        (tmp_path / f).symlink_to(folder / f)
    return tmp_path
