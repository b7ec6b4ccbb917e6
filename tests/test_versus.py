"""versus: the model beside FPFH + RANSAC on the same synthetic test pairs (what the main
command reports after training), and the KITTI view of a report."""

from __future__ import annotations

import jax
import numpy as np

from gmonet_jax import train
from gmonet_jax.config import get_config
from gmonet_jax.data.loader import make_batch
from gmonet_jax.data.sources import ThreeDMatchSource
from gmonet_jax.versus import kitti_results, versus_fpfh_3dmatch


def test_versus_fpfh_3dmatch_reports_both_methods_on_both_bands(tiny_synthetic_root):
    cfg = get_config("test")
    sample = ThreeDMatchSource(tiny_synthetic_root, "test")[0]
    params = train.init_state(cfg, make_batch(sample, cfg.data, training=False),
                              train.make_optimizer(cfg.train, 1)).params
    lines = []
    out = versus_fpfh_3dmatch(jax.device_get(params), cfg, tiny_synthetic_root, 1, log=lines.append)
    assert set(out) == {"3DMatch", "3DLoMatch"} and len(lines) == 2
    for band in out.values():
        assert band["pairs"] == 1 and band["samples"] == 250  # the test preset's only sample count
        for method in ("gmonet", "fpfh"):
            assert set(band[method]) == {"RR", "RR_pairs", "RRE", "RTE", "IR", "FMR"}
            assert 0.0 <= band[method]["IR"] <= 1.0 and band[method]["RR_pairs"] in (0.0, 1.0)


def test_kitti_results_adds_centimetres():
    class Report:
        def to_json(self):
            return {"results": {"5000": {"RTE": 0.123, "RTE_std": 0.01}}}

    row = kitti_results(Report())["results"]["5000"]
    assert np.isclose(row["RTE_cm"], 12.3) and np.isclose(row["RTE_cm_std"], 1.0)
