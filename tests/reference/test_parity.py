"""gmonet_jax.reference.parity: number-for-number equivalence with the PyTorch reference (GeoTransformer) on the
shared fixtures, block by block. Skips when ../shared/reference is absent."""

from __future__ import annotations

import pytest

from gmonet_jax import reference as R
from tests.reference.conftest import FIXTURES, fixture_copy, reference_folder


@pytest.fixture(scope="module", params=FIXTURES)
def comparison(request):
    folder = reference_folder(request.param)
    return folder, R.compare_folder(folder)


def test_every_tap_matches_the_reference(comparison):
    _, result = comparison
    expected = {"backbone.encoder1_1", "backbone.encoder4_3", "backbone.decoder2", "transformer.0", "transformer.1",
                "embedding_ref_rows16", "embedding_src_rows16", "out.ref_feats_c", "out.src_feats_f"}
    assert expected <= set(result["taps"])
    for name, v in result["taps"].items():
        assert v["rel"] < 1e-4, (name, v)
    assert result["max_rel"] < 1e-5  # float32 gives ~1e-6


def test_our_pyramid_equals_the_reference(comparison):
    _, result = comparison
    for level in result["pipeline"]["levels"]:
        assert level["max_point_error_rel"] <= 1e-6, level
        for kind in ("neighbors", "subsampling", "upsampling"):
            if kind in level:
                rows = level[kind]
                assert rows["other"] == 0, (level["level"], kind, rows)
                assert rows["tied"] <= 0.01 * (rows["equal"] + rows["tied"]), (level["level"], kind, rows)


def test_gt_patch_overlaps_and_coarse_matching(comparison):
    _, result = comparison
    g = result["gt_node_corr"]
    # our definition in the reference's float32 arithmetic reproduces its list exactly
    ra = g["reference_arithmetic"]
    assert ra["ok"] and ra["common"] == ra["pairs"] == g["reference"] and ra["max_overlap_error"] <= 1e-6, ra
    assert g["common"] == g["reference"] and g["ok"], g
    assert g["differing"] <= 0.02 * g["reference"], g  # only pairs at float32 ties of the reference's arithmetic
    assert result["coarse_matching"]["ok"], result["coarse_matching"]
    assert result["ok"]


def test_fine_matching_and_lgr_match_the_reference(comparison):
    """The reference layout's fine matching (log-domain OT with dustbin, mutual top-k with a confidence
    threshold) and count-scored LGR on the fixture's own patches: the log assignment, the selected
    correspondences and the estimated transform equal the reference's taps."""
    _, result = comparison
    f = result["fine_matching"]
    assert f["log_assignment"]["rel"] < 1e-5
    assert f["jaccard"] >= 0.99  # ties in the top-k may swap a few
    if "corr_scores" in f:
        assert f["corr_scores"]["rel"] < 1e-5 and f["ref_corr_points"]["rel"] < 1e-6
    assert f["lgr_ok"] and f["estimated_transform"]["rel"] < 1e-3
    assert result["checks"]["fine_matching"]


def test_device_estimator_matches_the_reference_from_our_outputs(comparison):
    """``eval.lgr_grouping = "reference"`` (registration.lgr.register_reference) from our network's outputs on the
    reference's pyramid, with our patches of it: the reference's correspondences and estimated transform (its
    settings read off meta.json); through our own pipeline it is reported."""
    _, result = comparison
    r = result["registration"]
    assert r["lgr_ok"] and r["jaccard"] >= 0.98 and r["estimated_transform"]["rel"] < 1e-3, r
    assert r["correspondences"] > 0 and result["checks"]["registration"]
    assert "estimated_transform" in result["pipeline"]["registration"]


@pytest.mark.slow
def test_fine_matching_without_state_dict_npz(tmp_path):
    folder = fixture_copy(tmp_path, FIXTURES[0])
    f = R.compare_fine_matching(folder)
    assert f["log_assignment"]["rel"] < 1e-5 and f["lgr_ok"]
