"""experiments.bench_fgmo_subsets on the real pair at test size: one row per K, variance and cost reported."""

import json


def test_rows_per_k(real_3dmatch, tmp_path):
    from experiments import bench_fgmo_subsets

    out = tmp_path / "k.json"
    rows = bench_fgmo_subsets.main(["--preset", "test", "--pairs", str(real_3dmatch), "--subsets", "1,4",
                                    "--draws", "3", "--repeats", "1", "--json", str(out)])
    assert [r["K"] for r in rows] == [1, 4]
    for r in rows:
        assert r["grad_rel_variance"] >= 0 and r["seconds"] > 0 and r["draws"] == 3
    assert rows[0]["loss_std"] > 0  # different subsets, different losses
    assert json.loads(out.read_text())["gt_correspondences"] > 0
