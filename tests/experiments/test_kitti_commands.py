"""The KITTI commands: preset, eval_kitti (FPFH, JSON layout, errors), train_kitti (one tiny step + evaluation)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import eval_kitti, train_kitti
from experiments.common import build_config
from gmonet_jax.config import get_config
from gmonet_jax.data.pyramid import with_calibrated_limits
from gmonet_jax.data.synthetic import lidar as L

TINY = L.SyntheticLidarConfig(seed=5, train_sequences=(0,), val_sequences=(6,), test_sequences=(8,),
                              sequence_length=30.0, lidar=L.LidarConfig(azimuth_resolution_deg=1.0))


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return L.generate_dataset(tmp_path_factory.mktemp("kitti_cmd") / "synthetic", TINY, progress=False)


def test_kitti_preset_matches_reference_notes():
    cfg = get_config("kitti")
    d, m = cfg.data, cfg.model
    assert d.num_stages == m.num_stages == 5 and d.voxel_size == 0.3
    radii = [d.base_radius * d.voxel_size * 2**i for i in range(5)]
    np.testing.assert_allclose(radii, [1.275, 2.55, 5.1, 10.2, 20.4])
    assert m.init_radius == pytest.approx(1.275) and m.init_sigma == pytest.approx(0.6)
    assert m.encoder_channels[-1] == m.transformer_input_dim == 2048 and m.hidden_dim == 128
    assert m.sigma_d == 4.8 and cfg.loss.circle_log_scale == 40.0
    assert d.neighbor_limits == ()  # calibrated from data by train_kitti
    assert (cfg.eval.ransac_distance, cfg.eval.ransac_n, cfg.eval.samples) == (0.3, 4, (5000,))
    assert cfg.train.learning_rate == 1e-4  # 5e-2 (paper) diverges with Adam: docs/interpretation.md
    # the reduced presets keep the structure and scale every length with the voxel
    cpu = get_config("kitti_cpu")
    assert cpu.model.num_stages == 5 and cpu.data.voxel_size == 0.6
    assert cpu.model.init_radius == pytest.approx(4.25 * 0.6) and cpu.model.sigma_d == pytest.approx(9.6)


def test_calibrate_limits_fills_empty_limits(tiny_root):
    cfg = get_config("kitti_tiny")
    src = L.kitti_source(tiny_root, "train", voxel_size=cfg.data.voxel_size)
    out = with_calibrated_limits(cfg, src, 2, log=lambda *_: None)
    assert len(out.data.neighbor_limits) == 3 and min(out.data.neighbor_limits) >= 3
    fixed = cfg.replace(data=cfg.data.replace(neighbor_limits=(7, 7, 7)))
    assert with_calibrated_limits(fixed, src, 2).data.neighbor_limits == (7, 7, 7)


def test_eval_kitti_fpfh_on_synthetic_split_json_layout(tiny_root, tmp_path):
    out = tmp_path / "r.json"
    res = eval_kitti.main(["--features", "fpfh", "--synthetic", str(tiny_root), "--split", "test", "--limit", "2",
                           "--ransac-iterations", "2000", "--json", str(out), "--no-progress"])
    data = json.loads(out.read_text())
    assert data["benchmark"] == "synthetic KITTI test" and data["pairs"] == 2 == res["pairs"]
    row = data["results"]["5000"]
    assert set(row) >= {"RR", "RR_pairs", "RRE", "RTE", "RTE_cm"}
    assert 0.0 <= row["RR_pairs"] <= 1.0
    assert all(p["criterion"] == "kitti" for p in data["per_pair"])
    # every pair's RRE / RTE are the errors of the returned estimate (identity when RANSAC finds nothing)
    for p in data["per_pair"]:
        assert p["success"] == (p["rre"] < 5 and p["rte"] < 2)


def test_eval_kitti_real_pair(shared_data, tmp_path):
    pairs = shared_data / "kitti" / "pairs"
    if not pairs.is_dir():
        pytest.skip("shared/data/kitti/pairs absent")
    out = tmp_path / "real.json"
    eval_kitti.main(["--features", "fpfh", "--pairs", str(pairs), "--ransac-iterations", "5000",
                     "--json", str(out), "--no-progress"])
    data = json.loads(out.read_text())
    assert data["pairs"] == 1 and data["pair_names"][0].endswith("seq05__000540__001319.npz")
    p = data["per_pair"][0]
    assert p["samples"] == 5000 and p["criterion"] == "kitti" and np.isfinite(p["inlier_ratio"])
    # what the command read: the raw velodyne pair, grid-subsampled at 0.3 m, with its GT (SOURCES.md: overlap
    # 0.486 at 0.3 m voxels and a 0.3 m threshold)
    from gmonet_jax.data.labels import overlap_ratio
    from gmonet_jax.data.sources import NpzPairSource

    s = eval_kitti.Voxelized(NpzPairSource(pairs), 0.3)[0]
    assert s.meta["benchmark"] == "KITTI" and 10000 < len(s.src) < 30000
    assert abs(overlap_ratio(s.src, s.ref, s.transform, 0.3) - 0.486) < 0.05


def test_eval_kitti_errors(tmp_path, tiny_root):
    with pytest.raises(SystemExit, match="exactly one of"):
        eval_kitti.main(["--features", "fpfh"])
    with pytest.raises(SystemExit, match="not a KITTI odometry root"):
        eval_kitti.main(["--features", "fpfh", "--data-root", str(tmp_path)])
    with pytest.raises(SystemExit, match="needs --checkpoint"):
        eval_kitti.main(["--features", "model", "--synthetic", str(tiny_root)])
    with pytest.raises(SystemExit, match="no such file"):
        eval_kitti.main(["--checkpoint", str(tmp_path / "nope"), "--synthetic", str(tiny_root)])
    with pytest.raises(SystemExit, match="--preset"):
        eval_kitti.main(["--features", "fpfh", "--preset", "nope", "--synthetic", str(tiny_root)])
    with pytest.raises(SystemExit, match="--preset"):
        build_config("nope", [])


def test_kitti_raw_root_through_eval(tiny_root, tmp_path):
    """--data-root on a raw KITTI layout (the synthetic one copied without its info file)."""
    import shutil

    root = tmp_path / "KITTI"
    shutil.copytree(tiny_root, root)
    (root / L.INFO_FILE).unlink()
    res = eval_kitti.main(["--features", "fpfh", "--data-root", str(root), "--sequences", "8", "--limit", "1",
                           "--ransac-iterations", "500", "--no-progress"])
    assert res["pairs"] == 1 and res["pair_names"][0].startswith("08 ")


def test_train_kitti_one_step_then_eval_checkpoint(tiny_root, tmp_path, capsys):
    """The single test that compiles a training step: kitti_tiny, one step, then both evaluations."""
    wd = tmp_path / "run"
    rc = train_kitti.main(["--synthetic-root", str(tiny_root), "--preset", "kitti_tiny", "--max-steps", "1",
                           "--workdir", str(wd), "--workers", "0", "--eval-pairs", "1", "--no-progress",
                           "--set", "eval.ransac_iterations=200"])
    assert rc == 0
    log = capsys.readouterr().out
    assert "SYNTHETIC outdoor LiDAR" in log and "neighbour limits calibrated" in log
    rows = [json.loads(r) for r in (wd / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["kind"] == "train" and np.isfinite(rows[0]["loss"])
    cfg = json.loads((wd / "config.json").read_text())
    assert cfg["name"] == "kitti_tiny" and len(cfg["data"]["neighbor_limits"]) == 3
    ev = json.loads((wd / "eval.json").read_text())
    assert ev["pairs"] == 1 and {"gmonet", "fpfh"} <= set(ev)
    assert set(ev["gmonet"]["250"]) >= {"RR", "RR_pairs", "RRE", "RTE_cm"}
    # the checkpoint through eval_kitti (its stored config, calibrated limits included)
    res = eval_kitti.main(["--checkpoint", str(wd), "--synthetic", str(tiny_root), "--limit", "1",
                           "--no-progress"])
    assert res["features"] == "model" and res["pairs"] == 1 and "250" in res["results"]
    # the same checkpoint through the on-device estimator, tuned with --set eval.* (other sections are refused)
    res = eval_kitti.main(["--checkpoint", str(wd), "--synthetic", str(tiny_root), "--limit", "1", "--no-progress",
                           "--estimator", "lgr", "--set", "eval.lgr_seeds=16", "--set", "eval.lgr_shortlist=128"])
    assert res["estimator"] == "lgr" and list(res["results"]) == ["all"] and res["pairs"] == 1
    with pytest.raises(SystemExit, match="only eval"):
        eval_kitti.main(["--checkpoint", str(wd), "--synthetic", str(tiny_root), "--set", "model.fine_dim=8"])
    with pytest.raises(SystemExit, match="lgr_seeds"):
        eval_kitti.main(["--checkpoint", str(wd), "--synthetic", str(tiny_root), "--set", "eval.lgr_seeds=0"])
    with pytest.raises(SystemExit, match="does not match --preset kitti"):
        eval_kitti.main(["--checkpoint", str(wd), "--preset", "kitti", "--synthetic", str(tiny_root)])


def test_eval_kitti_preset_keeps_the_checkpoints_learned_dustbin_score(tmp_path):
    """With --preset the protocol is the preset's, but ``eval.lgr_ot_alpha`` (a weight of an imported model)
    stays the checkpoint's."""
    import jax

    from gmonet_jax.checkpoint import export_numpy
    from gmonet_jax.model import gmonet

    cfg = get_config("test")
    stored = cfg.replace(eval=cfg.eval.replace(lgr_ot_alpha=0.75, ransac_iterations=7))
    path = export_numpy(gmonet.init_params(jax.random.PRNGKey(0), cfg.model), stored, tmp_path / "m.npz")
    _, used = eval_kitti.load_model(path, "test")
    assert used.eval.lgr_ot_alpha == 0.75 and used.eval.ransac_iterations == cfg.eval.ransac_iterations
