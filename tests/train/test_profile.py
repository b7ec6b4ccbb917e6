"""gmonet_jax.train.profile: the step's stages compose to the step's losses, and each has a backward."""

from __future__ import annotations

import jax
import numpy as np

from gmonet_jax import train
from gmonet_jax.config import get_config
from gmonet_jax.train import profile
from gmonet_jax.train.step import pair_loss
from tests.train.helpers import two_pair_batch


def test_stages_compose_to_the_pair_loss_and_differentiate(tiny_synthetic_root):
    cfg = get_config("test")
    singles, _ = two_pair_batch(tiny_synthetic_root, cfg)
    batch = jax.tree.map(jax.numpy.asarray, singles[0])
    tx = train.make_optimizer(cfg.train, 10)
    params = train.init_state(cfg, singles[0], tx).params
    key = jax.random.key(3)
    stages = profile.train_stages(cfg, params, batch, key, tx=tx)
    names = [s.name for s in stages]
    assert names[:3] == ["encoder (KPConv)", "geometric transformer", "overlap heads + decoder"]
    assert {"PGMO + L_cpgm", "FGMO + L_mbm", "optimizer (clip + Adam)"} <= set(names)

    _, m = pair_loss(params, batch, key, cfg)  # validation weights: every term computed
    by_name = {s.name: s for s in stages}
    circle, ov, prec = by_name["circle + overlap losses"].forward()()
    np.testing.assert_allclose([circle, ov, prec], [m.circle, m.overlap, m.coarse_precision], rtol=1e-5)
    pgm, _row_error = by_name["PGMO + L_cpgm"].forward()()
    (mbm,) = by_name["FGMO + L_mbm"].forward()()
    np.testing.assert_allclose([pgm, mbm], [m.pgm, m.mbm], rtol=1e-5)

    for s in stages:
        if not s.differentiable:
            continue
        grads = s.forward_backward()()
        shapes = jax.tree.map(np.shape, grads)
        assert shapes == jax.tree.map(np.shape, s.diff), s.name
        flat = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads)])
        assert np.all(np.isfinite(flat)) and np.any(flat != 0), s.name
