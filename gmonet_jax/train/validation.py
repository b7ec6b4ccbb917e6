"""Validation: mean losses and coarse precision over a loader's pairs, and a quick registration recall."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax import distributed
from gmonet_jax.config import Config
from gmonet_jax.data.loader import stack_batches
from gmonet_jax.inference import NetworkDescriber
from gmonet_jax.registration.evaluate import evaluate
from gmonet_jax.train.sharding import host_copy, metrics_to_host_local
from gmonet_jax.train.step import eval_step


def validate(params, cfg: Config, loader, *, max_pairs: int = 0, rr_samples=None, rr_pairs: int = 0,
             progress: bool = False) -> dict[str, float]:
    """Mean validation losses and coarse precision over ``loader`` (+ a quick registration recall).

    On several processes each one evaluates the pairs its loader builds (``rows = (count, index, index + 1)``,
    ``keep_tail``: every count-th pair) and the per-pair rows are gathered, in pair order, before the means.
    rr_pairs > 0: register that many validation pairs with the network (RANSAC, ``rr_samples`` interest
    points, split over the processes) and report their recall (RMSE criterion of the evaluation module when no
    gt.info applies).
    """
    local_params = jax.tree.map(jnp.asarray, host_copy(params))  # this process's own copy: local work only
    rows = []
    key = jax.random.PRNGKey(1234)
    block = loader.positions.block
    for _, b in loader.epoch_iter():
        i = loader.step - 1  # the pair's position in the epoch (the same whatever the number of processes)
        if max_pairs and i >= max_pairs:
            break
        m = eval_step(local_params, jax.tree.map(jnp.asarray, stack_batches([b])), jax.random.fold_in(key, i), cfg)
        rows.append((i, metrics_to_host_local(m)))
    loader.restore({"epoch": 0, "step": 0, "seed": loader.seed})
    if block > 1:
        rows = sorted((tuple(r) for part in distributed.gather_objects(rows) for r in part), key=lambda r: r[0])
    out = {k: float(np.mean([r[k] for _, r in rows])) for k in rows[0][1]} if rows else {}
    if rr_pairs > 0:

        n = min(rr_pairs, len(loader.source))
        samples = [loader.source[i] for i in range(n)]
        eval_cfg = cfg.eval.replace(samples=tuple(rr_samples or (min(cfg.eval.samples),)))
        report = evaluate(samples, NetworkDescriber(local_params, cfg, ladder=loader.ladder), eval_cfg,
                          benchmark="val", on_missing_info="rmse", features_name="gmonet",
                          progress=progress and distributed.is_primary())
        out["rr"] = float(report.summary(int(eval_cfg.samples[0]))["RR_pairs"])
    return out
