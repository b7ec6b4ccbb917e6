"""GMONet training: TrainState, the jitted optax step (network + PGMO + mini-batch FGMO + losses), validation.

One step (paper Sec. III-G, IV-A)::

    batch (B pairs, fixed budget) -> model.apply (vmapped over pairs)
      -> PGMO on superpoints (mass s from GT patch overlaps)  -> L_cpgm
      -> mini-batch FGMO on K subsets of m GT correspondences  -> L_mbm
      -> circle loss on superpoint features -> L_coc ; fine overlap BCE -> L_o
      -> total = lambda_c (L_coc + L_cpgm) + lambda_f (L_mbm + L_o) -> clipped Adam update

The step is pure: ``train_step(state, batch) -> (state, metrics)``, compiled once per padding budget. A
non-finite loss or gradient skips the update (params and optimizer state unchanged) and increments
``state.bad_steps``; the host loop stops after ``TrainConfig.max_bad_steps`` in a row. Data parallelism:
the pair axis B of the batch is sharded over a ``data`` mesh axis, params are replicated; XLA inserts the
gradient all-reduce, so the same code runs on 1 CPU, several GPUs, or several hosts. On several processes
(``gmonet_jax.distributed``) each one builds only its share of every global batch (``train.grouping =
"sequential"``), the global batch is assembled with ``jax.make_array_from_process_local_data``, only process 0
writes run files, and orbax checkpoints with every process taking part.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm.auto import tqdm

from gmonet_jax import distributed, losses
from gmonet_jax.checkpoint import Checkpointer, WorkdirLock, prepare_workdir, read_newest_meta
from gmonet_jax.common import quiet
from gmonet_jax.config import Config, TrainConfig, config_differences, config_from_dict, config_to_dict
from gmonet_jax.data.batch import Batch
from gmonet_jax.data.loader import PairLoader, calibrate_budget_ladder, make_batch, repad_batch, stack_batches
from gmonet_jax.data.pyramid import budget_ladder, choose_budget
from gmonet_jax.data.sources import RotatedSource, spread_subset
from gmonet_jax.errors import InputError
from gmonet_jax.inference import NetworkDescriber, check_params_match
from gmonet_jax.model import gmonet
from gmonet_jax.registration.evaluate import evaluate
from gmonet_jax.solvers import fgmo, pgmo
from gmonet_jax.solvers.costs import Side

logger = logging.getLogger(__name__)


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs on the device side (checkpointed whole by orbax)."""

    step: jax.Array  # () int32, optimizer steps taken (skipped steps included)
    params: Any
    opt_state: Any
    rng: jax.Array  # (2,) uint32 base key; step keys are fold_in(rng, step)
    bad_steps: jax.Array  # () int32, consecutive non-finite steps


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Clipped Adam (``cfg.optimizer = "sgd"``: SGD with heavy-ball momentum) with L2 weight decay, both with
    PyTorch's semantics, and per-epoch exponential learning-rate decay."""
    schedule = optax.exponential_decay(
        init_value=cfg.learning_rate,
        transition_steps=max(1, steps_per_epoch * cfg.lr_decay_epochs),
        decay_rate=cfg.lr_decay,
        staircase=True,
    )
    parts = []
    if cfg.grad_clip and cfg.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip))
    if cfg.weight_decay:
        parts.append(optax.add_decayed_weights(cfg.weight_decay))
    if cfg.optimizer == "sgd":  # PyTorch SGD: heavy-ball momentum on the (decayed) gradient
        parts.append(optax.trace(decay=cfg.momentum))
    else:
        parts.append(optax.scale_by_adam(b1=cfg.adam_b1, b2=cfg.adam_b2))
    parts.append(optax.scale_by_learning_rate(schedule))
    return optax.chain(*parts)


def init_state(cfg: Config, example_batch, tx: optax.GradientTransformation, seed: int | None = None) -> TrainState:
    """Fresh TrainState from an example (single-pair, unbatched) Batch."""
    seed = cfg.train.seed if seed is None else seed
    key = jax.random.PRNGKey(seed)
    init_key, rng = jax.random.split(key)
    params = gmonet.init(init_key, jax.tree.map(jnp.asarray, example_batch), cfg.model)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=rng,
                      bad_steps=jnp.zeros((), jnp.int32))


class PairMetrics(NamedTuple):
    """Per-pair scalars reported by the step (means over the batch on the host)."""

    loss: jax.Array
    circle: jax.Array
    pgm: jax.Array
    mbm: jax.Array
    overlap: jax.Array
    circle_count: jax.Array
    pgm_count: jax.Array
    mbm_count: jax.Array
    overlap_count: jax.Array
    coarse_precision: jax.Array
    pgmo_mass: jax.Array
    pgmo_row_error: jax.Array


def pair_loss(params, batch, key: jax.Array, cfg: Config, step: jax.Array | None = None
              ) -> tuple[jax.Array, PairMetrics]:
    """All GMONet losses for one (unbatched) pair. Solvers run only for the terms that are switched on, and
    (``step`` given) only once their warm-up (``loss.pgm_warmup_steps``, ``mbm_warmup_steps``) has passed; without
    ``step`` (validation) the graph-matching terms have their plateau weights (``loss.pgm_weight``, ``mbm_weight``)."""
    out = gmonet.apply(params, batch, cfg.model)
    lc = cfg.loss
    zero = jnp.zeros((), jnp.float32)
    izero = jnp.zeros((), jnp.int32)
    cref, csrc = out.coarse_mask[0], out.coarse_mask[1]

    key_circle = jax.random.fold_in(key, 1)  # FGMO's subsets keep ``key`` itself
    src_in_ref = out.coarse_points[1] @ batch.transform[:3, :3].T + batch.transform[:3, 3]
    circle, circle_n = losses.overlap_aware_circle_loss(
        out.coarse_feats[0], out.coarse_feats[1], batch.patch_overlap, cref, csrc, lc,
        ref_points=out.coarse_points[0], src_points_in_ref=src_in_ref, key=key_circle)

    mass = losses.transported_mass(batch.patch_overlap, cref, csrc, lc.circle_pos_threshold)
    weights = {t: jnp.asarray(getattr(lc, f"{t}_weight"), jnp.float32) if step is None
               else losses.term_weight(step, t, lc) for t in ("pgm", "mbm")}

    def when_weighted(term, compute, empty):
        # while a term's weight is 0 (its warm-up) its solver is skipped: ``step`` is one scalar for the whole
        # batch, so under the batch's vmap this stays a real branch
        if step is None or not losses.is_scheduled(term, lc):
            return compute()
        return jax.lax.cond(weights[term] > 0, compute, lambda: empty)

    def pgm_terms():
        sides = [Side(out.coarse_feats[i], out.coarse_points[i], out.coarse_overlap[i], out.coarse_mask[i])
                 for i in (0, 1)]
        sol = pgmo.pgmo_from_features(*sides, jax.lax.stop_gradient(mass), cfg.pgmo)
        lab_r, lab_s = losses.superpoint_match_labels(batch.patch_overlap, cref, csrc, lc.circle_pos_threshold)
        value, count = losses.partial_matching_loss(sol.row_scores, sol.col_scores, lab_r, lab_s, cref, csrc)
        return value, jnp.asarray(count, jnp.int32), jnp.asarray(sol.row_error, jnp.float32)

    def mbm_terms():
        fo = fgmo.fgmo_minibatch(key, Side(out.fine_feats[0], out.fine_points[0]),
                                 Side(out.fine_feats[1], out.fine_points[1]), batch.corr, batch.corr_mask, cfg.fgmo)
        value, count = losses.minibatch_matching_loss(fo.plans, fo.subset_valid, fo.node_mask)
        return value, jnp.asarray(count, jnp.int32)

    nothing = (zero, izero, zero)
    pgm, pgm_n, row_err = when_weighted("pgm", pgm_terms, nothing) if lc.use_pgm else nothing
    mbm, mbm_n = when_weighted("mbm", mbm_terms, (zero, izero)) if lc.use_mbm else (zero, izero)

    ov, ov_n = losses.overlap_loss(out.fine_overlap_logits, batch.fine_overlap, out.fine_mask)
    total = losses.combine(circle, pgm, mbm, ov, lc, weights["pgm"], weights["mbm"])
    prec, _ = losses.coarse_matching_precision(
        out.coarse_feats[0], out.coarse_feats[1], batch.patch_overlap, cref, csrc)
    metrics = PairMetrics(
        loss=total, circle=circle, pgm=pgm, mbm=mbm, overlap=ov,
        circle_count=jnp.asarray(circle_n, jnp.int32), pgm_count=jnp.asarray(pgm_n, jnp.int32),
        mbm_count=jnp.asarray(mbm_n, jnp.int32), overlap_count=jnp.asarray(ov_n, jnp.int32),
        coarse_precision=prec, pgmo_mass=mass, pgmo_row_error=jnp.asarray(row_err, jnp.float32))
    return total, metrics


def batch_loss(params, batch, key, cfg: Config, step: jax.Array | None = None) -> tuple[jax.Array, PairMetrics]:
    """Mean loss over the leading pair axis B of ``batch`` (vmap of :func:`pair_loss`; ``step`` as there)."""
    num = batch.lengths.shape[0]
    keys = jax.random.split(key, num)
    one = lambda p, b, k: pair_loss(p, b, k, cfg, step)
    totals, metrics = jax.vmap(one, in_axes=(None, 0, 0))(params, batch, keys)
    return jnp.mean(totals), metrics


def _tree_all_finite(tree) -> jax.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.array(True)


def _train_step(state: TrainState, batch, cfg: Config, steps_per_epoch: int):
    tx = make_optimizer(cfg.train, steps_per_epoch)
    key = jax.random.fold_in(state.rng, state.step)
    (loss, metrics), grads = jax.value_and_grad(batch_loss, has_aux=True)(state.params, batch, key, cfg,
                                                                          state.step)
    finite = jnp.isfinite(loss) & _tree_all_finite(grads)
    # Zero non-finite grads before the update so the (discarded) branch cannot poison anything.
    safe_grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
    updates, new_opt = tx.update(safe_grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    new_state = TrainState(
        step=state.step + 1,
        params=keep(new_params, state.params),
        opt_state=keep(new_opt, state.opt_state),
        rng=state.rng,
        bad_steps=jnp.where(finite, 0, state.bad_steps + 1),
    )
    extra = {"grad_norm": optax.tree.norm(grads), "finite": finite, "batch_loss": loss}
    return new_state, (metrics, extra)


#: ``train_step(state, batch, cfg, steps_per_epoch) -> (state, (PairMetrics, extra))``; jitted once per
#: (config, batch budget); donates ``state``. ``batch`` has a leading pair axis B. PairMetrics leaves are (B,);
#: ``extra`` holds the scalars ``grad_norm``, ``finite`` (False: the update was skipped) and ``batch_loss``.
train_step = jax.jit(_train_step, static_argnames=("cfg", "steps_per_epoch"), donate_argnums=0)


def _eval_step(params, batch, key, cfg: Config) -> PairMetrics:
    return batch_loss(params, batch, key, cfg)[1]


#: ``eval_step(params, batch, key, cfg) -> PairMetrics`` with (B,) leaves (losses + coarse precision).
eval_step = jax.jit(_eval_step, static_argnames=("cfg",))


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
        if name in ("circle", "pgm", "mbm"):
            cnt = np.asarray(getattr(m, name + "_count"))
            out[name] = float(v[cnt > 0].mean()) if np.any(cnt > 0) else 0.0
        else:
            out[name] = float(v.mean())
    for k, v in extra.items():
        out[k] = float(v)
    return out


# ----------------------------------------------------------------------------------------------------------
# The host loop
# ----------------------------------------------------------------------------------------------------------


class TrainingStopped(RuntimeError):
    """Raised when training cannot go on (e.g. too many non-finite steps in a row); the message says why."""


def plot_curves(log_path, png_path) -> None:
    """Training curves (total and per-term losses per step, validation per epoch) from the JSONL log."""
    import matplotlib  # deferred: slow to import, only for the plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: slow

    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    if not train:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["step"] for r in train]
    for key in ("loss", "circle", "pgm", "mbm", "overlap"):
        axes[0].plot(steps, [r[key] for r in train], label=key, lw=1)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].set_title("training losses")
    axes[0].legend()
    if val:
        vs = [r["step"] for r in val]
        axes[1].plot(vs, [r["loss"] for r in val], "o-", label="val loss")
        axes[1].plot(vs, [r["coarse_precision"] for r in val], "s-", label="val coarse precision")
        if any("rr" in r for r in val):
            axes[1].plot(vs, [r.get("rr", np.nan) for r in val], "^-", label="val registration recall")
        axes[1].legend()
    axes[1].set_xlabel("step")
    axes[1].set_title("validation")
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


class ClassGrouping:
    """``train.grouping = "class"``: single-pair items become steps of ``batch_size`` pairs with the same budget,
    resumably.

    Each budget class collects its own pending group, yielded when full. At the end of the epoch the pairs
    still pending (fewer than ``batch_size`` in each class) are not dropped: with ``ladder`` they are taken in
    arrival order in steps of ``batch_size``, each step re-padded to the first ladder class that holds all its
    pairs (``repad_batch``; no shape outside the ladder, so no new compilation). Only the last < ``batch_size`` pairs
    of an epoch are dropped (every step sees exactly ``batch_size`` pairs); the epoch order is a new
    permutation each epoch, so these are different pairs each time.

    The pairs read but not yet in a step are part of a checkpoint: :meth:`state` gives their loader positions
    (``epoch * n + step``) in arrival order and whether the epoch's leftovers are being taken (``flushing``: the
    loader has already moved to the next epoch); :meth:`restore` puts the rebuilt pairs back, so a resumed run
    forms the same steps as an uninterrupted one.
    """

    def __init__(self, batch_size: int, ladder=None, fine_level: int = 0):
        self.batch_size, self.ladder, self.fine_level = int(batch_size), ladder, int(fine_level)
        self._pending: list[tuple[int, Any, Batch]] = []  # (position, meta, batch) in arrival order
        self.flushing = False

    def state(self) -> dict[str, Any]:
        return {"pending": [k for k, _, _ in self._pending], "flushing": self.flushing}

    def restore(self, items) -> None:
        """``items``: (position, meta, batch) of :meth:`state`'s positions, in that order."""
        self._pending = list(items)

    def steps_after_reading(self) -> bool:
        """Whether the pairs pending now make another step once the epoch's pairs are all read."""
        return self.ladder is not None and len(self._pending) >= self.batch_size > 1

    def steps(self, items):
        """(metas, stacked batch) for every full step of ``items`` = (position, meta, batch), then the leftovers."""
        for item in items:
            self._pending.append(item)
            key = item[2].budget()
            same = [x for x in self._pending if x[2].budget() == key]
            if len(same) == self.batch_size:
                self._pending = [x for x in self._pending if x[2].budget() != key]
                yield [m for _, m, _ in same], stack_batches([b for _, _, b in same])
        if self.ladder is None or self.batch_size == 1:
            self._pending = []
            return
        self.flushing = True
        while len(self._pending) >= self.batch_size:
            group, self._pending = self._pending[:self.batch_size], self._pending[self.batch_size:]
            levels = choose_budget([row for _, _, b in group for row in b.lengths], self.ladder)
            budget = tuple(levels) + (levels[-1], group[0][2].budget()[-1])
            yield ([m for _, m, _ in group],
                   stack_batches([repad_batch(b, budget, self.fine_level) for _, _, b in group]))
        self._pending, self.flushing = [], False


def _group(items, batch_size: int, ladder=None, fine_level: int = 0):
    """:class:`ClassGrouping` over (meta, batch) items, without positions or state (tests, one-off use)."""
    return ClassGrouping(batch_size, ladder, fine_level).steps((i, m, b) for i, (m, b) in enumerate(items))


def _group_sequential(items, share: int, ladder, fine_level: int = 0):
    """Steps of consecutive pairs: every ``share`` items (this process's rows of one global batch) are padded to
    the first ladder class that holds every pair of the global batch - the per-level counts of the other
    processes' rows are gathered - and stacked. The steps do not depend on the number of processes."""
    group = []
    for meta, b in items:
        group.append((meta, b))
        if len(group) < share:
            continue
        lengths = np.concatenate([np.asarray(b.lengths) for _, b in group])  # (2 * share, L)
        if distributed.process_count() > 1:  # one small all-gather per step (a negligible share of a step)
            lengths = np.asarray(multihost_utils.process_allgather(lengths)).reshape(-1, lengths.shape[-1])
        levels = choose_budget(list(lengths), ladder)
        budget = tuple(levels) + (levels[-1], group[0][1].budget()[-1])
        yield [m for m, _ in group], stack_batches([repad_batch(b, budget, fine_level) for _, b in group])
        group = []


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


def train_and_evaluate(
    cfg: Config,
    workdir: str | Path,
    train_source,
    val_source=None,
    *,
    resume: bool = False,
    max_steps: int | None = None,
    num_workers: int = 2,
    val_pairs: int | None = None,
    val_rr_pairs: int = 0,
    progress: bool = True,
    on_step=None,
    log=None,
    overwrite: bool = False,
    init_params: Any = None,
) -> dict[str, Any]:
    """Train GMONet on ``train_source`` (any source of PairSamples), validating on ``val_source`` each epoch.

    Writes ``<workdir>/metrics.jsonl`` (one JSON row per step and per validation), ``<workdir>/curves.png``,
    ``<workdir>/config.json`` and orbax checkpoints (``<workdir>/checkpoints``). ``resume``: continue from the
    newest periodic checkpoint, exactly (same data order, augmentation and solver sampling as an uninterrupted
    run). ``init_params``: start from these parameters (fine-tuning, e.g. imported GeoTransformer weights; they
    must match ``cfg.model``) instead of a fresh initialisation; a resumed run ignores them.
    ``on_step(step, checkpointer)``: called after every step (tests use it to kill the process).
    Returns a summary dict (steps, epochs, wall time, compiled shapes, last/best validation metrics).

    The workdir is locked for the run (a second run on it is refused; the lock goes with the process). A
    workdir holding an earlier run is refused unless ``resume`` (continue it, with the same model config) or
    ``overwrite`` (delete it first): two runs' checkpoints are never mixed.
    """
    log = log or logger.info

    workdir = Path(workdir)
    primary = distributed.is_primary()  # several processes: process 0 owns the workdir's files and its lock
    log = log if primary else quiet
    if distributed.process_count() > 1 and cfg.train.grouping != "sequential":
        log(f"[train] {distributed.process_count()} processes: train.grouping 'sequential' (each process builds its "
            "share of every global batch; the batches do not depend on the number of processes)")
        cfg = cfg.replace(train=cfg.train.replace(grouping="sequential"))
    distributed.process_share(cfg.train.batch_size)  # batch_size must split evenly over the processes
    lock = None
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        if primary:
            lock = WorkdirLock(workdir).acquire()
    except OSError as e:
        raise InputError(f"workdir {workdir}: cannot create or write it ({e.strerror or e})") from None
    try:
        if primary:
            prepare_workdir(workdir, resume=resume, overwrite=overwrite, log=log)
        distributed.barrier("gmonet-train-workdir-ready")
        if resume:
            check_resume_config(workdir, cfg, log=log)
        if init_params is not None:

            check_params_match(init_params, cfg, source="initial parameters")
        return _train_locked(cfg, workdir, train_source, val_source, resume=resume, max_steps=max_steps,
                             num_workers=num_workers, val_pairs=val_pairs, val_rr_pairs=val_rr_pairs,
                             progress=progress, on_step=on_step, log=log, init_params=init_params)
    finally:
        if lock is not None:
            lock.release()


def check_resume_config(workdir: Path, cfg: Config, log=None) -> None:
    """Refuse to resume a checkpoint made with another model (it would not restore into this one's params);
    note other config differences (e.g. more epochs) and go on."""
    log = log or logger.info

    stored = read_newest_meta(workdir)
    if stored is None or "config" not in stored:
        return
    model_diffs, other_diffs = _config_conflicts(stored["config"], cfg)
    if model_diffs:
        raise InputError(
            f"--resume: the checkpoint in {workdir} is preset {stored['config'].get('name')!r} with another model "
            f"than this run's (preset {cfg.name!r}): {'; '.join(model_diffs[:3])}"
            f"{' ...' if len(model_diffs) > 3 else ''}. Resume with the same --preset and --set options, or "
            "choose another --workdir")
    if other_diffs:
        log(f"[train] --resume: config differs from the checkpoint's in {'; '.join(other_diffs[:4])}"
            f"{' ...' if len(other_diffs) > 4 else ''}")


def _config_conflicts(stored: dict, cfg: Config) -> tuple[list[str], list[str]]:
    """(model-field differences, other differences) between a checkpoint's stored config and ``cfg``."""
    try:
        old = config_from_dict(stored)
    except (ValueError, TypeError) as e:
        raise InputError(f"--resume: the checkpoint's stored config is not one this version reads ({e})") from None
    model, other = [], []
    for sec, name, va, vb in config_differences(old, cfg):
        (model if sec == "model" else other).append(f"{sec}.{name}: checkpoint {va!r}, now {vb!r}")
    return model, other


@dataclasses.dataclass
class _Run:
    """What one training run holds between its phases (:func:`_prepare_run`, :func:`_train_epoch`,
    :func:`_end_of_epoch`); ``step`` is the number of optimizer steps taken, ``saved_step`` that of the newest
    periodic checkpoint."""

    cfg: Config
    workdir: Path
    loader: Any
    val_loader: Any
    ladder: tuple
    mesh: Mesh
    ckpt: Any
    state: TrainState
    steps_per_epoch: int
    rows: tuple[int, int]  # this process's rows [start, stop) of every global batch
    primary: bool
    log: Any
    history: dict
    grouping: ClassGrouping | None = None  # train.grouping "class" (its pending pairs are checkpointed)
    rot_val_loader: Any = None  # train.val_rotated: the validation pairs with their sources turned (RotatedSource)
    step: int = 0
    saved_step: int = -1

    @property
    def log_path(self) -> Path:
        return self.workdir / "metrics.jsonl"

    def meta(self) -> dict[str, Any]:
        loader = self.loader.state()
        if self.grouping is not None and self.grouping.flushing:  # the loader is done with the epoch, the steps not
            loader.update(epoch=self.loader.epoch - 1, step=len(self.loader))
        return {"config": config_to_dict(self.cfg), "loader": loader, "history": self.history, "step": self.step,
                "grouping": self.grouping.state() if self.grouping is not None else None}

    def resume_from(self, meta: dict[str, Any], step: int) -> None:
        """Position, history and pending pairs of a checkpoint's :meth:`meta` (the state is restored apart)."""
        self.loader.restore(meta["loader"])
        self.history = meta.get("history", self.history)
        self.step = self.saved_step = step
        self.log(f"[train] resumed from step {step} (epoch {self.loader.epoch}, pair {self.loader.step})")
        pending = (meta.get("grouping") or {}).get("pending")
        if self.grouping is not None and pending:  # pairs read before the checkpoint, waiting for a step
            self.grouping.restore((k, *self.loader.pair_at(k)) for k in pending)
        elif self.grouping is not None and pending is None and self.cfg.train.batch_size > 1:
            self.log("[train] note: this checkpoint predates saved pending pairs; pairs that were waiting for a "
                     "full step of their size class at the checkpoint are skipped")

    def epoch_ends_here(self) -> bool:
        """No step of this epoch follows the one just taken (its checkpoint then waits for the validation)."""
        flushing = self.grouping is not None and self.grouping.flushing  # the loader is in the next epoch
        if not (flushing or self.loader.at_epoch_end()):
            return False
        return self.grouping is None or not self.grouping.steps_after_reading()

    def save_periodic(self) -> None:
        """A periodic checkpoint of the current step (at most one per step)."""
        if self.saved_step != self.step:
            self.ckpt.save(self.step, self.state, self.meta())
            self.saved_step = self.step

    def steps(self):
        """This epoch's remaining steps: (metas, host batch with this process's rows)."""
        if self.grouping is None:  # "sequential": no pair is left between steps, so nothing to save
            return _group_sequential(self.loader.epoch_iter(), self.rows[1] - self.rows[0], self.ladder,
                                     self.cfg.data.fine_level)
        return self.grouping.steps((self.loader.position(), m, b) for m, b in self.loader.epoch_iter())


def _prepare_run(cfg, workdir: Path, train_source, val_source, *, resume, num_workers, val_pairs, log,
                 init_params) -> _Run:
    """Loaders, size classes, mesh, checkpointer and the (fresh, given or restored) state of a run; the run
    files of a fresh run are reset, those of a resumed one cut back to its checkpoint."""


    tc = cfg.train
    train_source = spread_subset(train_source, tc.train_pairs)
    if val_source is not None:
        val_source = spread_subset(val_source, val_pairs or tc.val_pairs)
    if len(train_source) < tc.batch_size:
        raise ValueError(f"training source has {len(train_source)} pairs, fewer than batch_size={tc.batch_size}")
    # An explicit DataConfig.budget_ladder wins; otherwise size classes are calibrated on the training data.
    ladder = (budget_ladder(cfg.data) if cfg.data.budget_ladder
              else calibrate_budget_ladder(train_source, cfg.data, training=True, seed=tc.seed,
                                           num_classes=cfg.data.ladder_classes))
    index, count = distributed.process_index(), distributed.process_count()
    primary = index == 0
    rows = distributed.process_share(tc.batch_size)
    loader = PairLoader(train_source, cfg.data, training=True, seed=tc.seed, num_workers=num_workers, ladder=ladder,
                        rows=(tc.batch_size, *rows) if tc.grouping == "sequential" else None)
    val_loader = None
    if val_source is not None and len(val_source):
        val_loader = PairLoader(val_source, cfg.data, training=False, seed=tc.seed, num_workers=num_workers,
                                ladder=ladder, rows=(count, index, index + 1), keep_tail=True)
    rot_val_loader = None
    if val_loader is not None and tc.val_rotated:
        rot_val_loader = PairLoader(RotatedSource(val_source, seed=tc.seed), cfg.data, training=False, seed=tc.seed,
                                    num_workers=num_workers, ladder=ladder, rows=(count, index, index + 1),
                                    keep_tail=True)
    steps_per_epoch = max(1, len(loader) // tc.batch_size)
    mesh = data_mesh(tc.batch_size)

    first = make_batch(train_source[0], cfg.data, training=False, ladder=ladder)  # shapes for init only
    tx = make_optimizer(tc, steps_per_epoch)
    state = init_state(cfg, first, tx)
    if init_params is not None:
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), init_params)
        state = state.replace(params=params, opt_state=tx.init(params))
        log("[train] starting from the given initial parameters")
    run = _Run(cfg=cfg, workdir=workdir, loader=loader, val_loader=val_loader, rot_val_loader=rot_val_loader,
               ladder=ladder, mesh=mesh,
               ckpt=Checkpointer(workdir, max_to_keep=tc.max_to_keep, best_mode="max"),
               state=replicate(state, mesh),  # restored in place: the checkpoint lands with the mesh's sharding
               steps_per_epoch=steps_per_epoch, rows=rows, primary=primary, log=log, history={"best": None},
               grouping=ClassGrouping(tc.batch_size, ladder, cfg.data.fine_level) if tc.grouping == "class" else None)
    restored = run.ckpt.restore_latest(run.state, log=log) if resume else None
    if resume and restored is None:
        log(f"[train] --resume: no checkpoint in {workdir / 'checkpoints'}; starting from scratch")
    if restored is not None:
        run.state, meta = restored
        run.resume_from(meta, int(run.state.step))
    if primary:
        if restored is not None and run.log_path.exists():  # drop rows written after the checkpoint
            keep = [r for r in run.log_path.read_text().splitlines()
                    if r.strip() and json.loads(r).get("step", 0) <= run.step]
            run.log_path.write_text("".join(k + "\n" for k in keep))
        elif restored is None:
            run.log_path.unlink(missing_ok=True)
        (workdir / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=1, sort_keys=True))
    return run


def _train_epoch(run: _Run, logf, *, max_steps, on_step, progress: bool, shapes: set, t_start: float,
                 val_rr_pairs: int = 0) -> bool:
    """The steps of one epoch (from the loader's position) until the epoch or ``max_steps`` ends; whether the
    epoch's steps ran out (so its validation is due). ``train.val_every`` > 0 validates every that many steps
    as well (an epoch of a large dataset can be longer than a whole run)."""

    tc = run.cfg.train
    epoch = run.loader.epoch
    bar = tqdm(total=run.steps_per_epoch, initial=run.loader.step // tc.batch_size, disable=not progress,
               desc=f"epoch {epoch + 1}/{tc.epochs}", unit="step")
    t_prev = time.time()
    with contextlib.closing(bar):
        for _, batch in run.steps():
            shapes.add(batch.budget())
            run.state, (m, extra) = train_step(run.state, shard_batch(batch, run.mesh), run.cfg, run.steps_per_epoch)
            run.step += 1
            row = metrics_to_host(m, extra)
            now = time.time()
            row.update(kind="train", step=run.step, epoch=epoch, time=now - t_start,
                       pairs_per_s=tc.batch_size / max(now - t_prev, 1e-9))
            t_prev = now
            logf.write(json.dumps(row) + "\n")
            logf.flush()
            bar.set_postfix(loss=f"{row['loss']:.3f}", pairs_s=f"{row['pairs_per_s']:.2f}")
            bar.update(1)
            if int(run.state.bad_steps) >= tc.max_bad_steps:
                raise TrainingStopped(
                    f"{int(run.state.bad_steps)} consecutive steps had a non-finite loss or gradient (last at step "
                    f"{run.step}); updates were skipped. Lower train.learning_rate or check the data. The last "
                    f"good state is in {run.workdir / 'checkpoints'}.")
            if tc.val_every and run.step % tc.val_every == 0 and not run.epoch_ends_here():
                _validate(run, logf, epoch=epoch, val_rr_pairs=val_rr_pairs)
            if run.step % tc.checkpoint_every == 0 and not run.epoch_ends_here():
                run.save_periodic()  # (at an epoch's end the checkpoint follows the validation: _end_of_epoch)
            if on_step is not None:
                on_step(run.step, run.ckpt)
            if max_steps is not None and run.step >= max_steps:
                return False
    return True


def _end_of_epoch(run: _Run, logf, *, epoch: int, val_rr_pairs: int) -> dict[str, float]:
    """Validation (every process its share, gathered), the best checkpoint, the periodic one."""
    last_val = _validate(run, logf, epoch=epoch, val_rr_pairs=val_rr_pairs)
    run.save_periodic()
    return last_val


def _validate(run: _Run, logf, *, epoch: int, val_rr_pairs: int) -> dict[str, float]:
    """Validation (every process its share, gathered), its row in metrics.jsonl and the best checkpoint."""
    last_val: dict[str, float] = {}
    if run.val_loader is not None:
        last_val = validate(run.state.params, run.cfg, run.val_loader, rr_pairs=val_rr_pairs)
        if run.rot_val_loader is not None:  # the same pairs, each source turned by a random rotation
            rotated = validate(run.state.params, run.cfg, run.rot_val_loader, rr_pairs=val_rr_pairs)
            last_val.update({f"rot_{k}": v for k, v in rotated.items()})
        last_val.update(kind="val", step=run.step, epoch=epoch)
        logf.write(json.dumps(last_val) + "\n")
        logf.flush()
        metric = run.cfg.train.best_metric  # absent (e.g. rr without registrations): the coarse precision
        score = last_val.get(metric, last_val.get("coarse_precision", 0.0))
        if run.history["best"] is None or score > run.history["best"]["score"]:
            run.history["best"] = {"score": score, "step": run.step, "epoch": epoch}
        run.ckpt.save_best(run.step, run.state, run.meta(), score)
        run.log(f"[train] epoch {epoch + 1}, step {run.step}: " + ", ".join(
            f"{k} {v:.4f}" for k, v in last_val.items() if isinstance(v, float)))
    return last_val


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training: where it stopped (``step``), the last checkpoint that landed (``saved``, None when
    none did) and the workdir; ``str()`` is the one line a command prints."""

    def __init__(self, step: int, saved: int | None, workdir: Path):
        super().__init__(step, saved, workdir)
        self.step, self.saved, self.workdir = step, saved, workdir

    def __str__(self) -> str:
        if self.saved is None:
            return f"interrupted at step {self.step}, before the first checkpoint: nothing to resume in {self.workdir}"
        return (f"interrupted at step {self.step}; the last checkpoint is step {self.saved} in {self.workdir}: run the "
                "same command with --resume to continue from it")


def _train_locked(cfg, workdir: Path, train_source, val_source, *, resume, max_steps, num_workers, val_pairs,
                  val_rr_pairs, progress, on_step, log, init_params=None) -> dict[str, Any]:

    if not distributed.is_primary():
        log, progress = quiet, False
    run = _prepare_run(cfg, workdir, train_source, val_source, resume=resume, num_workers=num_workers,
                       val_pairs=val_pairs, log=log, init_params=init_params)
    tc = cfg.train
    shapes: set[tuple] = set()
    total_steps = tc.epochs * run.steps_per_epoch if max_steps is None else max_steps
    t_start = time.time()
    last_val: dict[str, float] = {}
    try:
        with contextlib.ExitStack() as stack:  # the loaders' workers stop on every way out
            logf = stack.enter_context(open(run.log_path if run.primary else os.devnull, "a"))  # noqa: SIM115
            stack.enter_context(run.loader)
            for val_loader in (run.val_loader, run.rot_val_loader):
                if val_loader is not None:
                    stack.enter_context(val_loader)
            while run.step < total_steps and run.loader.epoch < tc.epochs:
                epoch = run.loader.epoch
                if not _train_epoch(run, logf, max_steps=max_steps, on_step=on_step, progress=progress,
                                    shapes=shapes, t_start=t_start, val_rr_pairs=val_rr_pairs):
                    break  # stopped mid-epoch by max_steps
                last_val = _end_of_epoch(run, logf, epoch=epoch, val_rr_pairs=val_rr_pairs)
        run.save_periodic()
    except BaseException as e:
        # One process: wait for the checkpoints in flight, so they land. Several: leave at once - closing would
        # wait at orbax's barrier for peers that may be stuck in a collective with this process.
        if distributed.process_count() == 1:
            run.ckpt.wait()
            saved = run.ckpt.latest_step()
            run.ckpt.close()
        else:
            saved = run.saved_step if run.saved_step >= 0 else None
        if isinstance(e, KeyboardInterrupt):
            raise TrainingInterrupted(run.step, saved, workdir) from None
        raise
    run.ckpt.close()
    if run.primary:
        plot_curves(run.log_path, workdir / "curves.png")
    summary = {"steps": run.step, "epochs_done": run.loader.epoch, "wall_s": time.time() - t_start,
               "compiled_shapes": len(shapes), "budgets": sorted(shapes), "last_val": last_val,
               "best": run.history["best"], "workdir": str(workdir), "ladder": [list(c) for c in run.ladder]}
    log(f"[train] done: {run.step} steps, {len(shapes)} distinct compiled batch shapes, "
        f"{summary['wall_s']:.0f} s")
    return summary
