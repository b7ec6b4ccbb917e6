"""gmonet_jax.reference.folder: a reference folder's files and its fine-matching dustbin score."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax import reference as R
from gmonet_jax.errors import InputError
from gmonet_jax.reference.folder import fixture_alpha
from tests.reference.conftest import FIXTURES, fixture_copy, reference_folder


def test_a_folder_missing_a_file_is_named(tmp_path):
    (tmp_path / "snapshot.pth.tar").write_bytes(b"")
    (tmp_path / "inputs.npz").write_bytes(b"")
    with pytest.raises(InputError, match=r"no taps\.npz \(a reference folder holds snapshot\.pth\.tar, inputs\.npz"):
        R.compare_folder(tmp_path)


def test_a_folder_without_state_dict_npz_reads_the_snapshot(tmp_path):
    folder = fixture_copy(tmp_path, FIXTURES[0])
    with np.load(reference_folder(FIXTURES[0]) / "state_dict.npz") as z:
        want = float(z["optimal_transport.alpha"])
    assert fixture_alpha(folder) == want == fixture_alpha(reference_folder(FIXTURES[0]))
