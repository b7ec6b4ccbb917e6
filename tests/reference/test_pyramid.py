"""gmonet_jax.reference.pyramid: the reference's stacked pyramid as our ``Batch`` and back, and its comparison
with ours. The fixture tests skip when ../shared/reference is absent."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax import reference as R
from gmonet_jax.errors import InputError
from tests.reference.conftest import FIXTURES, reference_folder


def _inputs(name: str) -> tuple[dict[str, np.ndarray], int]:
    """(inputs.npz of a fixture, its number of pyramid levels)."""
    with np.load(reference_folder(name) / "inputs.npz", allow_pickle=False) as z:
        inputs = {k: z[k] for k in z.files}
    return inputs, sum(k.startswith("points_") for k in inputs)


@pytest.mark.parametrize("name", FIXTURES)
def test_stacked_rows_undo_batch_from_stacked(name):
    """Points come back in the stacked order bit for bit; the neighbour indices, made per cloud (shadow = the cloud's
    count), shift back to the stacked ones (shadow = the stacked count)."""
    inputs, levels = _inputs(name)
    batch = R.batch_from_stacked(inputs, levels)
    for i in range(levels):
        n0, n1 = (int(n) for n in batch.lengths[:, i])
        np.testing.assert_array_equal(R.stacked_rows(batch.points[i], batch.lengths[:, i]),
                                      np.asarray(inputs[f"points_{i}"], np.float32))
        nb = batch.neighbors[i]
        back = np.concatenate([np.where(nb[0, :n0] < n0, nb[0, :n0], n0 + n1),
                               np.where(nb[1, :n1] < n1, nb[1, :n1] + n0, n0 + n1)])
        np.testing.assert_array_equal(back, np.minimum(inputs[f"neighbors_{i}"], n0 + n1))


@pytest.mark.parametrize("name", FIXTURES)
def test_the_reference_pyramid_equals_itself(name):
    """compare_pyramid of the reference's own pyramid: the identity permutation, no point error, every row equal."""
    inputs, levels = _inputs(name)
    report, perms = R.compare_pyramid(R.batch_from_stacked(inputs, levels), inputs, levels)
    for level, row in enumerate(report["levels"]):
        assert row["max_point_error"] == 0.0, row
        assert all(np.array_equal(p, np.arange(len(p))) for p in perms[level])
        for kind in ("neighbors", "subsampling", "upsampling"):
            if kind in row:
                assert row[kind]["tied"] == row[kind]["other"] == 0, (level, kind, row[kind])


def test_an_index_into_the_other_cloud_is_refused():
    inputs = {"points_0": np.zeros((4, 3), np.float32), "lengths_0": np.array([2, 2]),
              "neighbors_0": np.array([[0, 2], [1, 4], [2, 3], [3, 4]])}  # row 0 (ref) names point 2 (src)
    with pytest.raises(InputError, match="neighbors_0: rows of cloud 0 index the other cloud's points"):
        R.batch_from_stacked(inputs, 1)
