"""Smoke runs of the benchmark commands on the smallest settings: each runs end to end, prints its table and
writes a JSON with the keys docs/benchmarks.md quotes (the numbers themselves belong to the benchmarks, not to
tests). bench_fgmo_subsets, bench_distributed and solver_experiments have their own tests; bench_model and
bench_train compile the whole network step for minutes and are `slow`."""

from __future__ import annotations

import json

import jax
import pytest

from experiments import bench_lgr, bench_model, bench_pipeline, bench_scaling, bench_solvers, bench_train
from gmonet_jax import checkpoint, train
from gmonet_jax.config import get_config
from gmonet_jax.data.loader import make_batch
from gmonet_jax.data.sources import ThreeDMatchSource
from gmonet_jax.paths import shared_data_dir

needs_shared = pytest.mark.skipif(shared_data_dir() is None or not (shared_data_dir() / "3dmatch").is_dir(),
                                  reason="needs ../shared/data/3dmatch")


def test_bench_solvers_quick(tmp_path, capsys):
    out = tmp_path / "s.json"
    bench_solvers.main(["--quick", "--json", str(out)])
    res = json.loads(out.read_text())
    assert res and "pgmo" in json.dumps(res).lower()
    assert capsys.readouterr().out.strip()


@needs_shared
def test_bench_pipeline_one_repeat(tmp_path, capsys):
    out = tmp_path / "p.json"
    bench_pipeline.main(["--repeats", "1", "--loader-epochs", "1", "--workers", "0", "--json", str(out)])
    res = json.loads(out.read_text())
    assert res["pair"] == "7-scenes-redkitchen__0__1" and res["repeats"] == 1
    assert "pair" in capsys.readouterr().out


def test_bench_lgr_on_two_pairs(tiny_synthetic_root, tmp_path, capsys):
    cfg = get_config("test")
    sample = ThreeDMatchSource(tiny_synthetic_root, "test")[0]
    params = train.init_state(cfg, make_batch(sample, cfg.data, training=False),
                              train.make_optimizer(cfg.train, 1)).params
    npz = checkpoint.export_numpy(jax.device_get(params), cfg, tmp_path / "init.npz")
    out = tmp_path / "l.json"
    res = bench_lgr.main(["--checkpoint", str(npz), "--data-root", str(tiny_synthetic_root), "--batch", "2",
                          "--repeats", "1", "--vs-ransac", "--json", str(out)])
    assert res["pairs"] == 2 and res["loop_s_per_pair"] > 0 and res["vmap_s_per_pair"] > 0
    assert res["loop_cpu_s_per_pair"] > 0
    v = res["vs_ransac"]
    from experiments.eval_3dmatch import protocol_eval

    assert v["registrations"] == 2 and v["samples"] == max(protocol_eval(cfg, "3dmatch").samples)  # the protocol's
    assert v["ransac_s"] > 0 and v["lgr_cpu_s"] > 0 and v["wall_ratio"] == pytest.approx(v["ransac_s"] / v["lgr_s"])
    assert json.loads(out.read_text())["preset"] == "test"
    text = capsys.readouterr().out
    assert "vmap over 2" in text and "RANSAC / LGR" in text


@pytest.mark.slow
@needs_shared
def test_bench_model_and_train_on_the_test_preset(tmp_path):
    m, t = tmp_path / "m.json", tmp_path / "t.json"
    bench_model.main(["--preset", "test", "--repeats", "1", "--json", str(m)])
    bench_train.main(["--preset", "test", "--repeats", "1", "--json", str(t), "--stages",
                      "--profile", str(tmp_path / "trace")])
    assert json.loads(m.read_text())["forward_s"] > 0
    res = json.loads(t.read_text())
    assert set(res["variants"]) >= {"full", "no_solvers"}
    stages = {r["stage"]: r for r in res["stages"]}
    assert stages["PGMO + L_cpgm"]["backward_s"] is not None and stages["optimizer (clip + Adam)"]["forward_s"] > 0
    # memory: every variant's and every differentiable stage's compiled temporaries, the backward's above 0
    assert all(v["temp_gb"] > 0 for v in res["variants"].values())
    assert stages["encoder (KPConv)"]["temp_gb"] > 0 and "temp_gb" not in stages["optimizer (clip + Adam)"]
    assert list((tmp_path / "trace").rglob("*.xplane.pb"))


@needs_shared
def test_bench_scaling_two_sizes(tmp_path, capsys):
    """Each size in its own process; the larger one over LARGE_INPUT_POINTS is downsampled and says so."""
    from gmonet_jax.api import LARGE_INPUT_POINTS

    out, png = tmp_path / "s.json", tmp_path / "s.png"
    bench_scaling.main(["--sizes", f"5000,{LARGE_INPUT_POINTS + 1000}", "--estimator", "ransac", "--json", str(out),
                        "--png", str(png)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["points"] for r in rows] == [5000, LARGE_INPUT_POINTS + 1000]
    assert rows[0]["kept"] == [] and len(rows[1]["kept"]) == 2 and max(rows[1]["kept"]) <= LARGE_INPUT_POINTS
    assert all(r["first_s"] > 0 and r["warm_s"] > 0 and r["peak_rss_gb"] > 0 for r in rows)
    assert png.stat().st_size > 0 and "| points per cloud |" in capsys.readouterr().out


def test_bench_model_reads_the_reference_column_from_a_bench_reference_json(tmp_path):
    from experiments.common import UserExit

    bad = tmp_path / "ref.json"
    bad.write_text('{"forward_s": 1.0}')
    with pytest.raises(UserExit, match="not a bench_reference result .'backbone_s'"):
        bench_model.main(["--preset", "test", "--reference-json", str(bad)])
