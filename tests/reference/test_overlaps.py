"""gmonet_jax.reference.overlaps: the GT superpoint-patch overlaps in the reference's float32 arithmetic. The
fixture test skips when ../shared/reference is absent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gmonet_jax import reference as R
from tests.reference.conftest import FIXTURES, reference_folder


def test_two_far_apart_patches_overlap_only_themselves():
    """Two superpoints a metre apart, each with four points within 1 cm, the same cloud on both sides: each patch
    overlaps its own copy fully and the other not at all (their spheres + radius do not meet)."""
    offsets = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], np.float32)
    nodes = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    fine = np.concatenate([offsets, offsets + nodes[1]])
    got = R.patch_overlaps_reference_arithmetic([fine, fine], [nodes, nodes], np.eye(4), patch_k=4, radius=0.05)
    assert got == {(0, 0): 1.0, (1, 1): 1.0}


@pytest.mark.parametrize("name", FIXTURES)
def test_reference_arithmetic_reproduces_the_reference_list(name):
    """On the reference's own pyramid the oracle gives exactly its GT superpoint correspondences."""
    folder = reference_folder(name)
    meta = json.loads((folder / "meta.json").read_text())
    with np.load(folder / "inputs.npz", allow_pickle=False) as z:
        inputs = {k: z[k] for k in z.files}
    with np.load(folder / "taps.npz", allow_pickle=False) as z:
        want = dict(zip(map(tuple, z["out.gt_node_corr_indices"].tolist()), z["out.gt_node_corr_overlaps"].tolist(),
                        strict=True))
    cfg = R.preset_from_meta(meta, inputs)
    levels, fine_level = cfg.model.num_stages, 1  # the reference's fine level
    batch = R.batch_from_stacked(inputs, levels)
    fine, nodes = ([batch.points[lv][c, : batch.lengths[c, lv]] for c in range(2)] for lv in (fine_level, levels - 1))
    got = R.patch_overlaps_reference_arithmetic(fine, nodes, inputs["transform"], cfg.data.patch_k,
                                                cfg.data.matching_radius)
    assert set(got) == set(want)
    assert max(abs(got[p] - want[p]) for p in want) <= 1e-6
