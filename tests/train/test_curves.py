"""gmonet_jax.train.curves: the curves of a metrics.jsonl, and none for a log without training rows."""

from __future__ import annotations

import json

from gmonet_jax import train


def test_plot_curves_draws_the_training_and_validation_rows(tmp_path):
    terms = dict(loss=3.0, circle=1.0, pgm=0.5, mbm=1.0, overlap=0.5)
    rows = [dict(kind="train", step=s, **terms) for s in (1, 2, 3)]
    rows.append(dict(kind="val", step=3, loss=2.5, coarse_precision=0.2, rr=0.1))
    log = tmp_path / "metrics.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    train.plot_curves(log, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 1000
    log.write_text(json.dumps(rows[-1]) + "\n")  # validation only: nothing to draw
    train.plot_curves(log, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
