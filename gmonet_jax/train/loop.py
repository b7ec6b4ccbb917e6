"""The run lifecycle of :func:`train_and_evaluate`: the workdir and resume checks, the run's loaders, mesh, state
and checkpointer (:class:`_Run`), its epochs of steps with their validations and checkpoints, and how it ends (a
summary, :class:`TrainingStopped`, or :class:`TrainingInterrupted` on Ctrl-C).

On several processes (``gmonet_jax.distributed``) each one builds only its share of every global batch
(``train.grouping = "sequential"``), only process 0 writes run files, and orbax checkpoints with every process
taking part.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
from tqdm.auto import tqdm

from gmonet_jax import distributed
from gmonet_jax.checkpoint import Checkpointer, WorkdirLock, prepare_workdir, read_newest_meta
from gmonet_jax.common import Replaceable, quiet
from gmonet_jax.config import Config, config_differences, config_from_dict, config_to_dict
from gmonet_jax.data.loader import PairLoader, calibrate_budget_ladder, make_batch
from gmonet_jax.data.pyramid import budget_ladder
from gmonet_jax.data.sources import RotatedSource, spread_subset
from gmonet_jax.errors import InputError
from gmonet_jax.inference import check_params_match
from gmonet_jax.train.curves import plot_curves
from gmonet_jax.train.grouping import ClassGrouping, group_sequential
from gmonet_jax.train.sharding import data_mesh, metrics_to_host, replicate, shard_batch
from gmonet_jax.train.step import TrainState, at_step, init_state, make_optimizer, train_step
from gmonet_jax.train.validation import validate

logger = logging.getLogger(__name__)


class TrainingStopped(RuntimeError):
    """Raised when training cannot go on (e.g. too many non-finite steps in a row); the message says why."""


@dataclasses.dataclass(frozen=True)
class TrainData:
    """The pairs of a run: ``train`` (any source of PairSamples) and ``val``, validated on each epoch (None or
    empty: no validation)."""

    train: Any
    val: Any = None


@dataclasses.dataclass(frozen=True)
class RunOptions(Replaceable):
    """How a run goes, beside its config: where it starts and stops, its workers and what it reports. None of
    them changes a step's math.

    ``resume``: continue from the newest periodic checkpoint, exactly (same data order, augmentation and solver
    sampling as an uninterrupted run); ``overwrite``: delete an earlier run in the workdir first.
    ``max_steps``: stop after that many optimizer steps (None: ``train.epochs`` epochs). ``num_workers``: the
    loaders' workers. ``val_pairs``: validate on that many pairs (None: ``train.val_pairs``); ``val_rr_pairs``:
    register that many of them for a quick registration recall. ``progress``: a tqdm bar. ``on_step(step,
    checkpointer)``: called after every step (tests use it to kill the process). ``log``: the run's lines (None:
    this module's logger). ``init_params``: start from these parameters (fine-tuning, e.g. imported
    GeoTransformer weights; they must match ``cfg.model``) instead of a fresh initialisation; a resumed run
    ignores them. ``init_step``: with ``init_params``, a warm start that continues a run's schedule at that step
    (e.g. from the weights a lost run exported there, ``export_numpy`` stores the step): the data order and
    augmentation (the rotation curriculum included), the learning-rate schedule, the L_cpgm / L_mbm warm-ups and
    the solver keys pick up where that run was; only the optimizer's moments start afresh (and, with
    ``train.batch_size`` > 1, the pairs the lost run held between steps are skipped).
    """

    resume: bool = False
    overwrite: bool = False
    max_steps: int | None = None
    num_workers: int = 2
    val_pairs: int | None = None
    val_rr_pairs: int = 0
    progress: bool = True
    on_step: Callable[[int, Checkpointer], None] | None = None
    log: Callable[[str], None] | None = None
    init_params: Any = None
    init_step: int = 0


def train_and_evaluate(cfg: Config, workdir: str | Path, data: TrainData,
                       options: RunOptions | None = None) -> dict[str, Any]:
    """Train GMONet on ``data.train``, validating on ``data.val`` each epoch; ``options``: :class:`RunOptions`
    (None: its defaults, a fresh run of ``train.epochs`` epochs).

    Writes ``<workdir>/metrics.jsonl`` (one JSON row per step and per validation), ``<workdir>/curves.png``,
    ``<workdir>/config.json`` and orbax checkpoints (``<workdir>/checkpoints``). Returns a summary dict (steps,
    epochs, wall time, compiled shapes, last/best validation metrics).

    The workdir is locked for the run (a second run on it is refused; the lock goes with the process). A
    workdir holding an earlier run is refused unless ``options.resume`` (continue it, with the same model
    config) or ``options.overwrite`` (delete it first): two runs' checkpoints are never mixed.
    """
    options = options or RunOptions()
    workdir = Path(workdir)
    primary = distributed.is_primary()  # several processes: process 0 owns the workdir's files and its lock
    log = (options.log or logger.info) if primary else quiet
    options = options.replace(log=log)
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
            prepare_workdir(workdir, resume=options.resume, overwrite=options.overwrite, log=log)
        distributed.barrier("gmonet-train-workdir-ready")
        if options.resume:
            check_resume_config(workdir, cfg, log=log)
        if options.init_step < 0 or (options.init_step and options.init_params is None):
            raise InputError(f"init_step={options.init_step}: a warm start's step must be >= 0 and needs "
                             "init_params (the weights exported at that step)")
        if options.init_params is not None:
            check_params_match(options.init_params, cfg, source="initial parameters")
        return _train_locked(cfg, workdir, data, options)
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
    options: RunOptions  # its ``log`` set (quiet on processes other than the first)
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
        self.options.log(f"[train] resumed from step {step} (epoch {self.loader.epoch}, pair {self.loader.step})")
        pending = (meta.get("grouping") or {}).get("pending")
        if self.grouping is not None and pending:  # pairs read before the checkpoint, waiting for a step
            self.grouping.restore((k, *self.loader.pair_at(k)) for k in pending)
        elif self.grouping is not None and pending is None and self.cfg.train.batch_size > 1:
            self.options.log("[train] note: this checkpoint predates saved pending pairs; pairs that were waiting "
                             "for a full step of their size class at the checkpoint are skipped")

    def start_at(self, step: int) -> None:
        """A warm start's position: the loader at the pairs of optimizer step ``step`` (nothing saved yet)."""
        epoch, within = divmod(step, self.steps_per_epoch)
        self.loader.restore({"epoch": epoch, "step": within * self.cfg.train.batch_size,
                             "seed": self.loader.seed})
        self.step = step
        pair = within * self.cfg.train.batch_size
        self.options.log(f"[train] warm start at step {step} (epoch {epoch + 1}, pair {pair}): the schedule "
                         "continues there, the optimizer's moments start afresh")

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
            return group_sequential(self.loader.epoch_iter(), self.rows[1] - self.rows[0], self.ladder,
                                     self.cfg.data.fine_level)
        return self.grouping.steps((self.loader.position(), m, b) for m, b in self.loader.epoch_iter())


def _prepare_run(cfg: Config, workdir: Path, data: TrainData, options: RunOptions) -> _Run:
    """Loaders, size classes, mesh, checkpointer and the (fresh, given or restored) state of a run; the run
    files of a fresh run are reset, those of a resumed one cut back to its checkpoint."""
    tc, log, num_workers = cfg.train, options.log, options.num_workers
    train_source, val_source = spread_subset(data.train, tc.train_pairs), data.val
    if val_source is not None:
        val_source = spread_subset(val_source, options.val_pairs or tc.val_pairs)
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
    if options.init_params is not None:
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), options.init_params)
        state = state.replace(params=params, opt_state=tx.init(params))
        log("[train] starting from the given initial parameters")
    if options.init_params is not None and options.init_step:
        if options.init_step >= tc.epochs * steps_per_epoch:
            raise InputError(f"init_step={options.init_step}: the run has only {tc.epochs * steps_per_epoch} steps "
                             f"({tc.epochs} epochs of {steps_per_epoch})")
        state = at_step(state, options.init_step)
    run = _Run(cfg=cfg, workdir=workdir, loader=loader, val_loader=val_loader, rot_val_loader=rot_val_loader,
               ladder=ladder, mesh=mesh,
               ckpt=Checkpointer(workdir, max_to_keep=tc.max_to_keep, best_mode="max"),
               state=replicate(state, mesh),  # restored in place: the checkpoint lands with the mesh's sharding
               steps_per_epoch=steps_per_epoch, rows=rows, primary=primary, options=options, history={"best": None},
               grouping=ClassGrouping(tc.batch_size, ladder, cfg.data.fine_level) if tc.grouping == "class" else None)
    restored = run.ckpt.restore_latest(run.state, log=log) if options.resume else None
    if options.resume and restored is None:
        log(f"[train] --resume: no checkpoint in {workdir / 'checkpoints'}; starting from scratch")
    if restored is not None:
        run.state, meta = restored
        run.resume_from(meta, int(run.state.step))
    elif options.init_params is not None and options.init_step:
        run.start_at(options.init_step)
    if primary:
        if restored is not None and run.log_path.exists():  # drop rows written after the checkpoint
            keep = [r for r in run.log_path.read_text().splitlines()
                    if r.strip() and json.loads(r).get("step", 0) <= run.step]
            run.log_path.write_text("".join(k + "\n" for k in keep))
        elif restored is None:
            run.log_path.unlink(missing_ok=True)
        (workdir / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=1, sort_keys=True))
    return run


@functools.cache
def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc (macOS, musl): nothing to trim
        return None


def release_host_memory() -> None:
    """Give the heap memory that compiling left behind back to the system (glibc's ``malloc_trim``; a no-op
    elsewhere). XLA's compile of a train step leaves ~1 GB of freed small blocks that glibc keeps; the step's own
    buffers then come on top, so a run's peak RSS is the compile's garbage plus the step (3dmatch, network step:
    5.48 -> 4.42 GB, docs/benchmarks.md). Called after each new batch shape's first step and each validation."""
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


def _train_epoch(run: _Run, logf, *, shapes: set, t_start: float) -> bool:
    """The steps of one epoch (from the loader's position) until the epoch or ``run.options.max_steps`` ends;
    whether the epoch's steps ran out (so its validation is due). ``train.val_every`` > 0 validates every that
    many steps as well (an epoch of a large dataset can be longer than a whole run)."""
    tc, opts = run.cfg.train, run.options
    epoch = run.loader.epoch
    bar = tqdm(total=run.steps_per_epoch, initial=run.loader.step // tc.batch_size, disable=not opts.progress,
               desc=f"epoch {epoch + 1}/{tc.epochs}", unit="step")
    t_prev = time.time()
    with contextlib.closing(bar):
        for _, batch in run.steps():
            compiles = batch.budget() not in shapes
            shapes.add(batch.budget())
            run.state, (m, extra) = train_step(run.state, shard_batch(batch, run.mesh), run.cfg, run.steps_per_epoch)
            run.step += 1
            row = metrics_to_host(m, extra)
            if compiles:  # its compile's garbage goes back before the next step's buffers come
                release_host_memory()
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
                _validate(run, logf, epoch=epoch)
            if run.step % tc.checkpoint_every == 0 and not run.epoch_ends_here():
                run.save_periodic()  # (at an epoch's end the checkpoint follows the validation: _end_of_epoch)
            if opts.on_step is not None:
                opts.on_step(run.step, run.ckpt)
            if opts.max_steps is not None and run.step >= opts.max_steps:
                return False
    return True


def _end_of_epoch(run: _Run, logf, *, epoch: int) -> dict[str, float]:
    """Validation (every process its share, gathered), the best checkpoint, the periodic one."""
    last_val = _validate(run, logf, epoch=epoch)
    run.save_periodic()
    return last_val


def _validate(run: _Run, logf, *, epoch: int) -> dict[str, float]:
    """Validation (every process its share, gathered), its row in metrics.jsonl and the best checkpoint."""
    last_val: dict[str, float] = {}
    if run.val_loader is not None:
        rr_pairs = run.options.val_rr_pairs
        last_val = validate(run.state.params, run.cfg, run.val_loader, rr_pairs=rr_pairs)
        if run.rot_val_loader is not None:  # the same pairs, each source turned by a random rotation
            rotated = validate(run.state.params, run.cfg, run.rot_val_loader, rr_pairs=rr_pairs)
            last_val.update({f"rot_{k}": v for k, v in rotated.items()})
        release_host_memory()  # the evaluation steps' compiles, as the train step's
        last_val.update(kind="val", step=run.step, epoch=epoch)
        logf.write(json.dumps(last_val) + "\n")
        logf.flush()
        metric = run.cfg.train.best_metric  # absent (e.g. rr without registrations): the coarse precision
        score = last_val.get(metric, last_val.get("coarse_precision", 0.0))
        if run.history["best"] is None or score > run.history["best"]["score"]:
            run.history["best"] = {"score": score, "step": run.step, "epoch": epoch}
        run.ckpt.save_best(run.step, run.state, run.meta(), score)
        run.options.log(f"[train] epoch {epoch + 1}, step {run.step}: " + ", ".join(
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


def _train_locked(cfg: Config, workdir: Path, data: TrainData, options: RunOptions) -> dict[str, Any]:
    if not distributed.is_primary():
        options = options.replace(log=quiet, progress=False)
    run = _prepare_run(cfg, workdir, data, options)
    tc, log, max_steps = cfg.train, options.log, options.max_steps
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
                if not _train_epoch(run, logf, shapes=shapes, t_start=t_start):
                    break  # stopped mid-epoch by max_steps
                last_val = _end_of_epoch(run, logf, epoch=epoch)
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
