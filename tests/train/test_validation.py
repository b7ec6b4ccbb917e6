"""gmonet_jax.train.validation (and the run's validation row): the rotated validation pairs."""

from __future__ import annotations

from gmonet_jax import train
from gmonet_jax.config import get_config
from gmonet_jax.data.loader import make_batch
from gmonet_jax.data.sources import ThreeDMatchSource
from gmonet_jax.train import loop


def test_val_rotated_adds_the_rotated_pairs_metrics(tiny_synthetic_root, monkeypatch, tmp_path):
    """``train.val_rotated``: the validation row carries, beside the plain metrics, the same metrics on the
    rotated copy of the pairs (``rot_*``), and the rotation reaches the network (the numbers differ)."""
    import types

    from gmonet_jax.data.loader import PairLoader
    from gmonet_jax.data.sources import RotatedSource

    cfg = get_config("test")
    src = ThreeDMatchSource(tiny_synthetic_root, "val")
    ladder = ((cfg.data.point_limit, cfg.data.point_limit, cfg.data.point_limit),)
    params = train.init_state(cfg, make_batch(src[0], cfg.data, training=False, ladder=ladder),
                              train.make_optimizer(cfg.train, 10)).params
    loaders = [PairLoader(s, cfg.data, training=False, seed=0, num_workers=0, ladder=ladder, keep_tail=True)
               for s in (src, RotatedSource(src, seed=0))]
    plain, rotated = (train.validate(params, cfg, ld, max_pairs=2) for ld in loaders)
    assert plain.keys() == rotated.keys() and plain["circle"] != rotated["circle"]

    run = types.SimpleNamespace(val_loader=loaders[0], rot_val_loader=loaders[1], state=types.SimpleNamespace(
        params=params), cfg=cfg, step=3, history={"best": None}, ckpt=types.SimpleNamespace(
        save_best=lambda *a: None), meta=lambda: {}, options=train.RunOptions(log=lambda m: None))
    monkeypatch.setattr(loop, "validate", lambda p, c, loader, rr_pairs: {"coarse_precision": 0.5 if loader is
                                                                          loaders[0] else 0.25})
    with open(tmp_path / "m.jsonl", "w") as logf:
        row = loop._validate(run, logf, epoch=0)
    assert row["coarse_precision"] == 0.5 and row["rot_coarse_precision"] == 0.25
    assert run.history["best"]["score"] == 0.5  # best_metric "rr" without registrations: the plain precision
    run.cfg = cfg.replace(train=cfg.train.replace(best_metric="rot_coarse_precision"))
    run.history = {"best": None}
    with open(tmp_path / "m.jsonl", "w") as logf:
        loop._validate(run, logf, epoch=0)
    assert run.history["best"]["score"] == 0.25
