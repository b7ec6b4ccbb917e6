"""Data parallelism: the ``data`` mesh, a global batch sharded over it, replicated state, host copies and the
batch-mean metrics of a step.

The pair axis B of the batch is sharded over a ``data`` mesh axis, params are replicated; XLA inserts the
gradient all-reduce, so the same step runs on 1 CPU, several GPUs, or several hosts. On several processes
(``gmonet_jax.distributed``) each one builds only its share of every global batch, the global batch is assembled
with ``jax.make_array_from_process_local_data`` and the per-pair metrics are all-gathered.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from gmonet_jax import distributed
from gmonet_jax.train.step import PairMetrics


def data_mesh(batch_size: int, devices=None) -> Mesh:
    """A 1-D ``data`` mesh: on each process, as many of its local devices as divide its share of ``batch_size``
    (one process: as many devices as divide ``batch_size``), in process order."""
    count = distributed.process_count()
    share = batch_size // count if batch_size % count == 0 else batch_size
    if devices is None:
        devices = [d for p in range(count) for d in
                   [d for d in jax.devices() if d.process_index == p][:math.gcd(share, jax.local_device_count())]]
    else:
        devices = list(devices)[:math.gcd(batch_size, len(devices)) or 1]
    return Mesh(np.array(devices), ("data",))


def shard_batch(batch, mesh: Mesh):
    """One global batch on the mesh, split along ``data``, from this process's rows of it (the whole batch for
    one process; :func:`gmonet_jax.distributed.process_share` rows otherwise)."""
    sharding = NamedSharding(mesh, P("data"))
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def replicate(tree, mesh: Mesh):
    """Replicate a pytree (params, optimizer state) on every device of the mesh (every process must pass the
    same values)."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def host_copy(tree):
    """A replicated (possibly multi-process) pytree as numpy arrays on this host."""
    return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array) else x, tree)


def metrics_to_host_local(metrics: PairMetrics) -> dict[str, float]:
    """:func:`metrics_to_host` of metrics computed on this process alone (no gathering)."""
    return _metric_means(jax.device_get(metrics), {})


def metrics_to_host(metrics: PairMetrics, extra: dict) -> dict[str, float]:
    """Batch-mean floats for logging (count-weighted terms are averaged over pairs that had support); the
    per-pair values of every process are gathered first."""
    if distributed.process_count() > 1:
        metrics = multihost_utils.process_allgather(metrics, tiled=True)
    return _metric_means(jax.device_get(metrics), jax.device_get(extra))


def _metric_means(m: PairMetrics, extra: dict) -> dict[str, float]:
    out = {}
    for name in PairMetrics._fields:
        v = np.asarray(getattr(m, name), np.float64)
        if name in ("circle", "pgm", "mbm", "fine_circle"):
            cnt = np.asarray(getattr(m, name + "_count"))
            out[name] = float(v[cnt > 0].mean()) if np.any(cnt > 0) else 0.0
        else:
            out[name] = float(v.mean())
    for k, v in extra.items():
        out[k] = float(v)
    return out
