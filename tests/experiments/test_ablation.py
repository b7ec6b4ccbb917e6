"""experiments.ablation: variants x seeds trained and evaluated alike, resumable, its table read from the runs."""

from __future__ import annotations

import json

import pytest

from experiments import ablation


def _args(root, workdir, *extra):
    return ["--preset", "test", "--variants", "baseline,mbm", "--seeds", "0", "--workdir", str(workdir),
            "--max-steps", "2", "--synthetic-root", str(root), "--eval-pairs", "2", "--samples", "250",
            "--estimators", "ransac", "--real-pairs", "none", "--train-arg=--workers", "--train-arg=0",
            "--train-arg=--val-rr-pairs", "--train-arg=0", *extra]


@pytest.mark.slow  # two training subprocesses: ~65 s of CPU
def test_two_variants_train_evaluate_resume_and_tabulate(tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    wd = tmp_path / "abl"
    result = ablation.main(_args(tiny_synthetic_root, wd))
    # only the loss switches differ between the variants' runs
    base = json.loads((wd / "baseline-s0" / "config.json").read_text())
    mbm = json.loads((wd / "mbm-s0" / "config.json").read_text())
    assert (base["loss"]["use_pgm"], base["loss"]["use_mbm"], mbm["loss"]["use_pgm"], mbm["loss"]["use_mbm"]) == (
        False, False, False, True)
    assert (base["loss"]["use_fine_circle"], mbm["loss"]["use_fine_circle"]) == (True, False)
    assert {k: v for k, v in base.items() if k != "loss"} == {k: v for k, v in mbm.items() if k != "loss"}
    # the table's numbers are the per-run evaluation files'
    for v in ("baseline", "mbm"):
        own = json.loads((wd / f"{v}-s0" / "ablation_eval.json").read_text())
        run = result["runs"][v]["0"]
        assert run["rr"] == own and run["steps"] == 2 and run["wall_s"] > 0
    written = json.loads((wd / "ablation.json").read_text())
    assert written["runs"] == result["runs"]
    md = (wd / "ablation.md").read_text()
    rr = 100 * result["runs"]["mbm"]["0"]["rr"]["synthetic 3DMatch"]["ransac"]["250"]
    assert f"| mbm | {rr:.1f} ({rr:.1f}-{rr:.1f})" in md and "Table II" in md
    # the fine level's quality, read back from the same files: IR and FMR per set at the most samples
    ir = 100 * result["runs"]["baseline"]["0"]["rr"]["synthetic 3DLoMatch"]["ir"]["250"]
    assert 0 <= ir <= 100 and f"{ir:.1f} ({ir:.1f}-{ir:.1f})" in md.split("IR |")[-1] and "FMR" in md
    assert (wd / "ablation.png").stat().st_size > 10_000

    # an existing workdir needs --resume; with it, finished runs are neither retrained nor re-evaluated, and a
    # run whose evaluation is missing is evaluated again
    with pytest.raises(SystemExit, match="--resume"):
        ablation.main(_args(tiny_synthetic_root, wd))
    (wd / "mbm-s0" / "ablation_eval.json").unlink()
    # one written before the inlier ratios were recorded is evaluated again too
    stale = wd / "baseline-s0" / "ablation_eval.json"
    stale.write_text(json.dumps({k: {e: r for e, r in row.items() if e not in ("ir", "fmr")}
                                 for k, row in json.loads(stale.read_text()).items()}))
    monkeypatch.setattr(ablation.subprocess, "run", lambda *a, **k: pytest.fail("a finished run was retrained"))
    again = ablation.main(_args(tiny_synthetic_root, wd, "--resume"))
    assert again["runs"] == result["runs"]


def test_bad_options_are_one_line(tmp_path):
    with pytest.raises(SystemExit, match="unknown \\['nope'\\]"):
        ablation.main(["--workdir", str(tmp_path), "--variants", "baseline,nope"])
    with pytest.raises(SystemExit, match="estimators"):
        ablation.main(["--workdir", str(tmp_path), "--estimators", "icp"])


def test_the_fine_circle_loss_supervises_the_fine_features_exactly_where_l_mbm_is_off(tmp_path):
    args = ablation.build_parser().parse_args(["--workdir", str(tmp_path)])
    for variant, (use_pgm, use_mbm) in ablation.VARIANTS.items():
        cmd = " ".join(ablation.train_command(args, variant, 0, resume=False))
        assert f"loss.use_pgm={str(use_pgm).lower()}" in cmd and f"loss.use_mbm={str(use_mbm).lower()}" in cmd
        assert f"loss.use_fine_circle={str(not use_mbm).lower()}" in cmd


def test_bench_train_times_the_ablations_variants_with_its_switches():
    """bench_train --ablation compiles exactly the configs the ablation trains (the switches its commands set)."""
    from experiments import bench_train
    from gmonet_jax.config import get_config

    cfg = get_config("indoor_cpu")
    timed = dict(bench_train.variant_configs(cfg, ablation=True))
    assert list(timed) == list(ablation.VARIANTS)
    for variant, c in timed.items():
        use_pgm, use_mbm = ablation.VARIANTS[variant]
        assert (c.loss.use_pgm, c.loss.use_mbm, c.loss.use_fine_circle) == (use_pgm, use_mbm, not use_mbm)
        assert c.replace(loss=cfg.loss) == cfg  # nothing else differs
    with pytest.raises(SystemExit):
        bench_train.main(["--ablation", "--per-solver"])


def test_training_seconds_add_the_chunks_of_a_resumed_run(tmp_path):
    rows = [{"kind": "train", "time": t} for t in (1.0, 2.0, 10.0)] + [{"kind": "val"}] + \
           [{"kind": "train", "time": t} for t in (0.5, 4.0)]
    m = tmp_path / "metrics.jsonl"
    m.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    assert ablation.training_seconds(m) == pytest.approx(14.0)
    assert ablation.training_seconds(tmp_path / "missing.jsonl") == 0.0


def test_a_difference_is_starred_only_beyond_both_seed_ranges_and_one_pair():
    def run(rr):
        return {"steps": 2, "wall_s": 1.0, "rr": {"real 3DLoMatch": {"pairs": 10, "ransac": {"5000": rr}}}}

    def result(counted, pgm):
        return {"estimators": ["ransac"], "samples": [5000], "counted_pairs": {"real 3DLoMatch": counted},
                "runs": {"baseline": {"0": run(0.0), "1": run(0.0)}, "pgm": {"0": run(pgm[0]), "1": run(pgm[1])}}}

    # both seeds one pair more: +10 points, no seed spread - but that is one pair of 10, not more
    assert "+10.0 |" in ablation.table(result(10, (0.1, 0.1)))
    assert "+10.0* |" in ablation.table(result(20, (0.1, 0.1)))  # two pairs of 20
    assert "+15.0 |" in ablation.table(result(20, (0.0, 0.3)))  # within the pgm seeds' range (30 points)
    assert "pairs entering RR: real 3DLoMatch 20" in ablation.table(result(20, (0.1, 0.1)))
