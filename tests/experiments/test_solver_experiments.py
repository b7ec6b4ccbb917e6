"""experiments.solver_experiments: every study runs at --quick size and writes what it promises; the outlier
metrics against hand-built plans."""

import json

import numpy as np
import pytest

from experiments import solver_experiments as se


def test_match_metrics_on_hand_built_plans():
    # 4 columns: 0, 1 inliers matched to rows 2, 0; columns 2, 3 outliers; row 1 and 3 are outlier rows
    match = np.array([2, 0, -1, -1])
    q = np.full(4, 0.25)
    partial = np.zeros((4, 4))
    partial[2, 0], partial[0, 1] = 0.25, 0.25  # only the inliers carry mass
    m = se.match_metrics(partial, match, q)
    assert m == {"precision": 1.0, "recall": 1.0, "outlier_mass": 0.0, "matches_output": 2}
    balanced = partial.copy()
    balanced[1, 2], balanced[3, 3] = 0.25, 0.25  # a balanced plan must also place the outliers
    m = se.match_metrics(balanced, match, q)
    assert m["precision"] == 0.5 and m["recall"] == 1.0 and m["outlier_mass"] == 0.5
    wrong = partial.copy()
    wrong[:, 0] = [0.2, 0.0, 0.05, 0.0]  # column 0's arg-max is the wrong row
    m = se.match_metrics(wrong, match, q)
    assert m["precision"] == 0.5 and m["recall"] == 0.5


def test_every_study_runs_quick(tmp_path):
    done = se.main(["--study", "all", "--quick", "--out", str(tmp_path)])
    assert set(done) == set(se.STUDIES)
    for name in se.STUDIES:
        assert (tmp_path / f"{name}.png").stat().st_size > 5000
        data = json.loads((tmp_path / f"{name}.json").read_text())
        assert data["quick"] is True and data["device"]["platform"] == "cpu"
    out = json.loads((tmp_path / "outliers.json").read_text())
    for method in ("pgmo", "sinkhorn", "fgmo", "pot_partial", "pgmo_s_minus20", "pgmo_s_plus20"):
        for key in ("precision", "recall", "outlier_mass"):
            assert len(out["methods"][method][key]) == len(out["ratios"])
    # at 50 % outliers the partial solvers keep their precision and the balanced ones lose it
    i = out["ratios"].index(0.5)
    prec = {k: v["precision"][i] for k, v in out["methods"].items()}
    assert prec["pot_partial"] > prec["sinkhorn"] + 0.2 and prec["pgmo"] > prec["sinkhorn"] + 0.2
    grads = json.loads((tmp_path / "gradients.json").read_text())
    assert max(r["fd_rel_error_max"] for r in grads["rows"] if r["epsilon"] >= 0.1) < 1e-3


def test_unknown_study_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        se.main(["--study", "nope"])
    assert e.value.code == 2 and "nope" in capsys.readouterr().err
