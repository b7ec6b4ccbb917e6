"""versus: the model beside FPFH + RANSAC on the same synthetic test pairs (what the main
command reports after training), and the KITTI view of a report."""

from __future__ import annotations

import jax
import numpy as np
import pytest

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
    params = jax.device_get(params)
    other = jax.tree.map(lambda a: a * 0.5, params)  # another model: its own rows, same pairs and protocol
    out = versus_fpfh_3dmatch(params, cfg, tiny_synthetic_root, 1, log=lines.append, others={"other": (other, cfg)})
    assert set(out) == {"3DMatch", "3DLoMatch"} and len(lines) == 2
    assert all("this run" in ln and "shipped 'other'" in ln and "FPFH+RANSAC" in ln for ln in lines)
    for band in out.values():
        assert band["pairs"] == 1 and band["samples"] == 250  # the test preset's only sample count
        for method in ("gmonet", "other", "fpfh"):
            assert set(band[method]) == {"RR", "RR_pairs", "RRE", "RTE", "IR", "FMR"}
            assert 0.0 <= band[method]["IR"] <= 1.0 and band[method]["RR_pairs"] in (0.0, 1.0)
    assert out["3DMatch"]["other"]["IR"] != out["3DMatch"]["gmonet"]["IR"]  # really the other model's features
    with pytest.raises(ValueError, match="fpfh"):
        versus_fpfh_3dmatch(params, cfg, tiny_synthetic_root, 1, others={"fpfh": (other, cfg)})


def test_kitti_results_adds_centimetres():
    class Report:
        def to_json(self):
            return {"results": {"5000": {"RTE": 0.123, "RTE_std": 0.01}}}

    row = kitti_results(Report())["results"]["5000"]
    assert np.isclose(row["RTE_cm"], 12.3) and np.isclose(row["RTE_cm_std"], 1.0)
