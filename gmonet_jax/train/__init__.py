"""GMONet training: the jitted optax step (network + PGMO + mini-batch FGMO + losses), validation, the run.

One module per part, read in this order:

- :mod:`~gmonet_jax.train.step`: ``TrainState``, the optimizer, ``pair_loss`` / ``batch_loss`` and the pure,
  jitted ``train_step(state, batch, cfg, steps_per_epoch) -> (state, metrics)`` and ``eval_step``.
- :mod:`~gmonet_jax.train.sharding`: the ``data`` mesh (the pair axis B sharded, params replicated), host copies
  and the batch-mean metrics of a step.
- :mod:`~gmonet_jax.train.grouping`: how single pairs become steps of one padding budget (``train.grouping``).
- :mod:`~gmonet_jax.train.validation`: ``validate`` (losses, coarse precision, a quick registration recall).
- :mod:`~gmonet_jax.train.curves`: ``plot_curves`` (``curves.png`` from ``metrics.jsonl``).
- :mod:`~gmonet_jax.train.loop`: ``train_and_evaluate(cfg, workdir, TrainData(train, val), RunOptions(...))``,
  the run from its workdir checks to its summary (resume, epochs, checkpoints, ``TrainingStopped``,
  ``TrainingInterrupted``).
"""

from gmonet_jax.train.curves import plot_curves
from gmonet_jax.train.grouping import ClassGrouping
from gmonet_jax.train.loop import (
    RunOptions,
    TrainData,
    TrainingInterrupted,
    TrainingStopped,
    check_resume_config,
    train_and_evaluate,
)
from gmonet_jax.train.sharding import (
    data_mesh,
    host_copy,
    metrics_to_host,
    metrics_to_host_local,
    replicate,
    shard_batch,
)
from gmonet_jax.train.step import (
    PairMetrics,
    TrainState,
    at_step,
    batch_loss,
    eval_step,
    init_state,
    make_optimizer,
    pair_loss,
    train_step,
)
from gmonet_jax.train.validation import validate

__all__ = [
    "ClassGrouping",
    "PairMetrics",
    "RunOptions",
    "TrainData",
    "TrainState",
    "TrainingInterrupted",
    "TrainingStopped",
    "at_step",
    "batch_loss",
    "check_resume_config",
    "data_mesh",
    "eval_step",
    "host_copy",
    "init_state",
    "make_optimizer",
    "metrics_to_host",
    "metrics_to_host_local",
    "pair_loss",
    "plot_curves",
    "replicate",
    "shard_batch",
    "train_and_evaluate",
    "train_step",
    "validate",
]
