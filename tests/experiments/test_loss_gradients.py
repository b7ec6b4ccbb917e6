"""experiments.loss_gradients: per-term gradients are the gradients of that term alone, cosines are right, the
command writes its JSON (the last two slow: eager gradients of the whole network, ~2 min under load)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments import loss_gradients as lg
from gmonet_jax import train
from gmonet_jax.config import get_config
from gmonet_jax.data.loader import make_batch
from gmonet_jax.data.sources import ThreeDMatchSource


def _pair(root, cfg):
    ladder = ((cfg.data.point_limit,) * cfg.data.num_stages,)
    b = make_batch(ThreeDMatchSource(root, "train")[0], cfg.data, training=False, ladder=ladder)
    return jax.tree.map(jnp.asarray, b)


def test_term_config_switches_one_term():
    cfg = get_config("test")
    for term in lg.TERMS:
        flags = lg.term_config(cfg, term).loss
        assert [getattr(flags, f"use_{t}") for t in lg.TERMS] == [t == term for t in lg.TERMS]
    assert lg.term_config(cfg, "pgm").pgmo == cfg.pgmo  # nothing else changes


@pytest.mark.slow
def test_rows_are_single_term_gradients(tiny_synthetic_root):
    cfg = get_config("test")
    b = _pair(tiny_synthetic_root, cfg)
    params = train.init_state(cfg, b, train.make_optimizer(cfg.train, 1)).params
    key = jax.random.key(0)
    rows = lg.gradient_rows(params, b, cfg, key, (0.03, 1.0), ())
    assert [(r["term"], r["epsilon"]) for r in rows] == [("circle", None), ("overlap", None), ("pgm", 0.03),
                                                         ("pgm", 1.0)]
    by = {(r["term"], r["epsilon"]): r for r in rows}
    assert abs(by[("circle", None)]["cos_circle"] - 1.0) < 1e-5  # a gradient is parallel to itself
    for r in rows:
        assert np.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 and -1 - 1e-5 <= r["cos_circle"] <= 1 + 1e-5
    # independent recomputation of one row: the overlap loss alone, from the training loss's own metrics
    only = lg.term_config(cfg, "overlap")
    assert (only.loss.use_overlap, only.loss.use_circle, only.loss.use_pgm, only.loss.use_mbm) == (
        True, False, False, False)
    (value, m), g = jax.value_and_grad(lambda p: train.pair_loss(p, b, key, only), has_aux=True)(params)
    np.testing.assert_allclose(by[("overlap", None)]["loss"], float(m.overlap), rtol=1e-5)
    np.testing.assert_allclose(by[("overlap", None)]["grad_norm"], float(optax.tree.norm(g)), rtol=1e-4)
    # the temperature reaches the solver: two epsilons give two different PGM losses
    assert by[("pgm", 0.03)]["loss"] != by[("pgm", 1.0)]["loss"]


@pytest.mark.slow
def test_command_writes_json(tiny_synthetic_root, tmp_path, capsys):
    out = tmp_path / "g.json"
    rows = lg.main(["--synthetic-root", str(tiny_synthetic_root), "--preset", "test", "--num-pairs", "1",
                    "--pgmo-eps", "0.5", "--json", str(out)])
    data = json.loads(out.read_text())
    assert data["preset"] == "test" and len(data["rows"]) == len(rows) == 4
    assert "cos(circle)" in capsys.readouterr().out
