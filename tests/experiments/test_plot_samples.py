"""experiments.plot_samples: RR-vs-samples table and figure from eval_3dmatch JSON files."""

import json

import pytest

from experiments import plot_samples


def _eval_json(path, benchmark, rr_by_samples):
    results = {str(n): {"RR": sum(rr) / len(rr), "per_seed": [{"RR": v} for v in rr]}
               for n, rr in rr_by_samples.items()}
    path.write_text(json.dumps({"benchmark": benchmark, "pairs": 4, "seeds": [0, 1], "results": results}))
    return path


def test_table_and_figure(tmp_path):
    a = _eval_json(tmp_path / "a.json", "3DMatch", {5000: [0.5, 0.75], 250: [0.25, 0.25]})
    b = _eval_json(tmp_path / "b.json", "3DMatch", {5000: [0.25, 0.25], 250: [0.0, 0.0]})
    c = _eval_json(tmp_path / "c.json", "3DLoMatch", {1000: [0.1, 0.1]})
    png, out = tmp_path / "fig.png", tmp_path / "t.json"
    rows = plot_samples.main(["--run", f"GMONet={a}", "--run", f"FPFH={b}", "--run", f"GMONet={c}",
                              "--png", str(png), "--json", str(out)])
    assert [r["label"] for r in rows] == ["GMONet", "FPFH", "GMONet"]
    assert rows[0]["samples"] == [5000, 250] and rows[0]["RR"] == [0.625, 0.25]
    text = plot_samples.table(rows)
    assert "62.5+-12.5" in text and "25.0" in text and text.count("\n") == 3
    assert png.stat().st_size > 10_000 and json.loads(out.read_text())[2]["benchmark"] == "3DLoMatch"


def test_bad_runs_are_named(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit) as e:
        plot_samples.main(["--run", f"x={bad}"])
    assert e.value.code == 2 and "bad.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot_samples.main(["--run", "no-equals-sign"])


def test_lgr_runs_are_one_value(tmp_path):
    a = _eval_json(tmp_path / "a.json", "3DMatch", {5000: [0.5], 250: [0.25]})
    lg = tmp_path / "l.json"
    lg.write_text(json.dumps({"benchmark": "3DMatch", "pairs": 4, "seeds": [0],
                              "results": {"all": {"RR": 0.75, "RR_pairs": 0.7, "per_seed": [{"RR": 0.75}]}}}))
    rows = plot_samples.main(["--run", f"RANSAC={a}", "--run", f"LGR={lg}", "--png", str(tmp_path / "f.png"),
                              "--metric", "RR"])
    assert rows[1]["samples"] == [] and rows[1]["RR_all"] == 0.75
    assert "all points" in plot_samples.table(rows) and (tmp_path / "f.png").is_file()
