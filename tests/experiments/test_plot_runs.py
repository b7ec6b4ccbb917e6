"""experiments.plot_runs: learning curves of several runs from their metrics.jsonl."""

from __future__ import annotations

import json

import pytest

from experiments import plot_runs


def _fake_run(folder, slope: float):
    folder.mkdir()
    rows = [{"kind": "train", "step": s, "coarse_precision": slope * s, "circle": 1 - slope * s, "mbm": 3.0,
             "overlap": 0.7} for s in range(1, 101)]
    rows.append({"kind": "val", "step": 100, "coarse_precision": 0.5, "rot_coarse_precision": 0.2, "rr": 0.25})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_curves_are_block_means_and_the_picture_is_written(tmp_path):
    _fake_run(tmp_path / "a", 0.001)
    _fake_run(tmp_path / "b", 0.002)
    out = plot_runs.main(["--run", f"a={tmp_path / 'a'}", "--run", f"b={tmp_path / 'b'}", "--png",
                          str(tmp_path / "c.png"), "--window", "50", "--json", str(tmp_path / "c.json")])
    assert (tmp_path / "c.png").stat().st_size > 10_000
    cp = out["b"]["train"]["coarse_precision"]
    assert cp["steps"] == [50, 100] and cp["values"] == pytest.approx([0.002 * 25.5, 0.002 * 75.5])
    val = json.loads((tmp_path / "c.json").read_text())["a"]["val"][0]
    assert val["rr"] == 0.25 and val["rot_coarse_precision"] == 0.2


def test_a_folder_without_metrics_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        plot_runs.main(["--run", f"x={tmp_path}", "--png", str(tmp_path / "c.png")])
    assert e.value.code == 2 and "no metrics.jsonl" in capsys.readouterr().err
