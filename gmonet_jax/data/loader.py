"""PairSample -> fixed-shape Batch (:func:`make_batch`) and the parallel, deterministic, resumable loader.

``make_batch`` runs on the host: point limit (random subsample), augmentation (training), the pyramids of both
clouds (:mod:`gmonet_jax.data.pyramid`), the labels under the GT transform (:mod:`gmonet_jax.data.labels`),
then pads everything to the smallest class of the budget ladder that fits.
"""

from __future__ import annotations

import functools
import hashlib
import os
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gmonet_jax.config import DataConfig
from gmonet_jax.data import labels as lab
from gmonet_jax.data.augment import augment_pair, sample_rng
from gmonet_jax.data.batch import Batch, PairSample
from gmonet_jax.data.pyramid import (
    CloudPyramid,
    budget_ladder,
    build_pyramid,
    choose_budget,
    ladder_from_counts,
    level_counts,
    nearest_bound,
    pad_rows,
)
from gmonet_jax.geometry import apply_transform, check_rigid

_EXECUTOR = None


def _executor():
    global _EXECUTOR
    if _EXECUTOR is None:
        from concurrent.futures import ThreadPoolExecutor

        _EXECUTOR = ThreadPoolExecutor(1, thread_name_prefix="gmonet-pyramid")
    return _EXECUTOR


def limit_points(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """Random subset of ``limit`` points (without replacement) when there are more; order kept."""
    if len(points) <= limit:
        return points
    keep = np.sort(rng.choice(len(points), size=limit, replace=False))
    return points[keep]


def prepare_points(sample: PairSample, cfg: DataConfig, rng: np.random.Generator) -> PairSample:
    """Optional input voxelisation at ``voxel_size`` (``cfg.voxelize_input``), then the random point limit."""
    src, ref = np.asarray(sample.src, np.float32), np.asarray(sample.ref, np.float32)
    if cfg.voxelize_input:
        from gmonet_jax.data.pyramid import grid_subsample

        src, ref = grid_subsample(src, cfg.voxel_size), grid_subsample(ref, cfg.voxel_size)
    src = limit_points(src, cfg.point_limit, rng)
    ref = limit_points(ref, cfg.point_limit, rng)
    return sample._replace(src=src, ref=ref)


@dataclass
class Timings:
    """Wall times (s) of the last make_batch call, and process CPU times (s, all threads) of its stages, for the
    benchmark (CPU times are robust to other load on a shared machine). The pyramid stage also computes each
    cloud's superpoint patches beside its pyramid (``patches``: the longer of the two, inside ``pyramid``);
    ``labels`` is the rest of the labels (close pairs, overlaps, patch overlap, correspondences)."""

    prepare: float = 0.0
    pyramid: float = 0.0
    patches: float = 0.0
    labels: float = 0.0
    pad: float = 0.0
    cpu_pyramid: float = 0.0
    cpu_labels: float = 0.0
    cpu_pad: float = 0.0


def make_batch(sample: PairSample, cfg: DataConfig, *, training: bool, seed: int = 0, epoch: int = 0,
               ladder: Sequence[Sequence[int]] | None = None, timings: Timings | None = None,
               threads: bool = False, position: int | None = None, clouds: dict | None = None) -> Batch:
    """One pair -> :class:`~gmonet_jax.data.batch.Batch` (shapes in its docstring; cloud 0 = ref, 1 = src).

    Randomness (point limit, augmentation when ``training and cfg.augment``, correspondence subset) comes from
    (seed, epoch, sample.meta["index"]) only (epoch ignored when not training, so validation is repeatable).
    ``ladder`` defaults to ``budget_ladder(cfg)``. ``threads``: build
    the two pyramids concurrently (single-pair latency; the loader parallelises over pairs instead).
    ``position``: the pair's place in the run (the loader's global position), for the rotation curriculum
    ``cfg.augment_rotation_ramp``. ``clouds``: a dict that keeps the reference cloud's pyramid and patches by
    its config and a digest of its prepared points, read before building one - for pairs that share their
    reference (the rotation search's turns: only the source turns, so its pyramids are not kept); the batch is the
    same with or without it.
    """
    t0 = time.perf_counter()
    index = int(sample.meta.get("index", 0))
    name = f"pair {sample.meta.get('scene', '')} {sample.meta.get('ref_id', '')}<-{sample.meta.get('src_id', '')}"
    rng = sample_rng(seed, epoch if training else 0, index)  # evaluation batches do not change with the epoch
    check_rigid(sample.transform, name=f"{name}: transform")
    sample = prepare_points(sample, cfg, rng)
    if training and cfg.augment:
        sample = augment_pair(sample, cfg, rng, position)
    if not (0 <= cfg.fine_level < cfg.num_stages):
        raise ValueError(f"DataConfig.fine_level={cfg.fine_level} outside [0, num_stages={cfg.num_stages})")
    t1, c1 = time.perf_counter(), time.process_time()
    patch_s = [0.0, 0.0]

    def pyramid_and_patches(points, which):  # per cloud; the patches need only this cloud's levels
        key = (None if clouds is None or which != "ref"
               else (cfg, hashlib.blake2b(points.tobytes(), digest_size=16).digest()))
        if key in (clouds or {}):
            return clouds[key]
        pyr = build_pyramid(points, cfg, name=f"{name} ({which})")
        tp = time.perf_counter()
        patches = cloud_patches(pyr, cfg)
        patch_s[which == "src"] = time.perf_counter() - tp
        if key is not None:
            clouds[key] = (pyr, patches)
        return pyr, patches

    if threads:  # the two clouds in two threads (the numba kernels release the GIL)
        fut = _executor().submit(pyramid_and_patches, sample.src, "src")
        pyr_ref, ref_patches = pyramid_and_patches(sample.ref, "ref")
        pyr_src, src_patches = fut.result()
    else:
        pyr_ref, ref_patches = pyramid_and_patches(sample.ref, "ref")
        pyr_src, src_patches = pyramid_and_patches(sample.src, "src")
    t2, c2 = time.perf_counter(), time.process_time()
    ladder = budget_ladder(cfg) if ladder is None else ladder
    budget = choose_budget([pyr_ref.lengths, pyr_src.lengths], ladder)
    labels = compute_labels(pyr_ref, pyr_src, sample.transform, cfg, budget, rng,
                            patches=(ref_patches, src_patches), executor=_executor() if threads else None)
    t3, c3 = time.perf_counter(), time.process_time()
    batch = pad_pair(pyr_ref, pyr_src, sample.transform, labels, cfg, budget)
    t4, c4 = time.perf_counter(), time.process_time()
    if timings is not None:
        timings.prepare, timings.pyramid, timings.labels, timings.pad = t1 - t0, t2 - t1, t3 - t2, t4 - t3
        timings.cpu_pyramid, timings.cpu_labels, timings.cpu_pad = c2 - c1, c3 - c2, c4 - c3
        timings.patches = max(patch_s)
    return batch


def cloud_patches(pyr: CloudPyramid, cfg: DataConfig) -> np.ndarray:
    """Superpoint patches of one cloud (fine level -> coarsest level), (Nc, patch_k), shadow = fine count."""
    f, c = cfg.fine_level, cfg.num_stages - 1
    bound = nearest_bound(cfg, f, c) if f < c else None
    return lab.superpoint_patches(pyr.points[f], pyr.points[c], cfg.patch_k, nearest_bound=bound)


def compute_labels(pyr_ref: CloudPyramid, pyr_src: CloudPyramid, transform: np.ndarray, cfg: DataConfig,
                   budget: Sequence[int], rng: np.random.Generator,
                   patches: tuple[np.ndarray, np.ndarray] | None = None, executor=None) -> dict[str, np.ndarray]:
    """Padded labels (see Batch): fine_overlap (2, Nf), patches (2, Nc, k), patch_overlap (Nc, Nc), corr (C, 2),
    corr_mask (C,). One pass over the fine level gives every close pair; the three labels use it. ``patches``:
    the two clouds' :func:`cloud_patches` when already computed (make_batch builds them beside each pyramid).
    ``executor``: a thread pool for half of the close-pair search (single-pair latency)."""
    f, c = cfg.fine_level, cfg.num_stages - 1
    ref_f, src_f = pyr_ref.points[f], pyr_src.points[f]
    m, n = len(ref_f), len(src_f)
    src_f_in_ref = apply_transform(src_f.astype(np.float64), transform)
    radius = max(cfg.matching_radius, cfg.overlap_radius)
    pi, qj, d = lab.close_pairs(ref_f, src_f_in_ref, radius, executor=executor)
    # fine overlap labels (nearest partner within overlap_radius <=> any partner within it)
    def within(r):  # the close pairs closer than r (no copy when that is all of them)
        if r >= radius:
            return pi, qj
        keep = d < r
        return pi[keep], qj[keep]

    ref_ov = np.zeros(budget[f], np.float32)
    src_ov = np.zeros(budget[f], np.float32)
    oi, oj = within(cfg.overlap_radius)
    ref_ov[oi] = 1.0
    src_ov[oj] = 1.0
    # patches (distances are frame-invariant: each cloud in its own frame)
    ref_patches, src_patches = patches or (cloud_patches(pyr_ref, cfg), cloud_patches(pyr_src, cfg))
    ci, cj = within(cfg.matching_radius)
    pairs, ov = lab.patch_overlap_from_pairs(ci, cj, ref_patches, src_patches, m, n)
    nc = budget[c]
    dense = np.zeros((nc, nc), np.float32)
    dense[pairs[:, 0], pairs[:, 1]] = ov
    # GT fine correspondences: all matches, a random subset when above the budget
    cap = cfg.max_correspondences
    if len(ci) > cap:
        keep = np.sort(rng.choice(len(ci), size=cap, replace=False))
        ci, cj = ci[keep], cj[keep]
    corr = np.empty((cap, 2), np.int32)
    corr[:, 0], corr[:, 1] = m, n
    corr[: len(ci), 0], corr[: len(ci), 1] = ci, cj
    corr_mask = np.zeros(cap, bool)
    corr_mask[: len(ci)] = True
    patches = np.stack([pad_rows(ref_patches, nc, m), pad_rows(src_patches, nc, n)]).astype(np.int32)
    return {"fine_overlap": np.stack([ref_ov, src_ov]), "patches": patches, "patch_overlap": dense,
            "corr": corr, "corr_mask": corr_mask}


def _stack_padded(arrays, rows: int, fills, dtype) -> np.ndarray:
    """The two clouds' arrays stacked to (2, rows, ...): cloud c's rows, then ``fills[c]`` (its shadow or 0)."""
    out = np.empty((2, rows) + arrays[0].shape[1:], dtype)
    for c in range(2):
        k = len(arrays[c])
        out[c, :k] = arrays[c]
        out[c, k:] = fills[c]
    return out


def pad_pair(pyr_ref: CloudPyramid, pyr_src: CloudPyramid, transform: np.ndarray, labels: dict[str, np.ndarray],
             cfg: DataConfig, budget: Sequence[int]) -> Batch:
    """Stack the two pyramids (ref, src) padded to ``budget``; index arrays padded with their shadow index."""
    L = cfg.num_stages
    lengths = np.array([pyr_ref.lengths, pyr_src.lengths], np.int32)  # (2, L)
    pyrs = (pyr_ref, pyr_src)

    points = tuple(_stack_padded([p.points[l] for p in pyrs], budget[l], (0.0, 0.0), np.float32)
                   for l in range(L))
    neighbors = tuple(_stack_padded([p.neighbors[l] for p in pyrs], budget[l], lengths[:, l], np.int32)
                      for l in range(L))
    sub = tuple(_stack_padded([p.subsampling[l] for p in pyrs], budget[l + 1], lengths[:, l], np.int32)
                for l in range(L - 1))
    up = tuple(_stack_padded([p.upsampling[l] for p in pyrs], budget[l], lengths[:, l + 1], np.int32)
               for l in range(L - 1))
    return Batch(points=points, lengths=lengths, neighbors=neighbors, subsampling=sub, upsampling=up,
                 transform=np.asarray(transform, np.float32), **labels)


def repad_batch(batch: Batch, budget: Sequence[int], fine_level: int) -> Batch:
    """One pair's Batch re-padded to another ``budget`` (Batch.budget() form: L level budgets, Nc, C) that still
    holds its real points; ``fine_level`` = DataConfig.fine_level (the level of fine_overlap and the patches).

    Rows beyond the real counts are padding only, so they can be cut or added: added rows get exactly what
    :func:`pad_pair` gives them (0 for points and labels, the level's shadow index - the real count, unchanged -
    for index arrays), and the result equals building the pair at that budget.
    """
    budget = tuple(int(b) for b in budget)
    old = batch.budget()
    L = batch.num_levels
    if len(budget) != len(old) or budget[L] != budget[L - 1] or budget[-1] != old[-1]:
        raise ValueError(f"budget {budget} does not fit the layout of {old} (levels, Nc = last level, same C)")
    need = np.asarray(batch.lengths).max(0)
    if any(budget[l] < need[l] for l in range(L)):
        raise ValueError(f"budget {budget[:L]} cannot hold the pair's real per-level counts {need.tolist()}")
    f = int(fine_level)
    if batch.points[f].shape[1] != batch.fine_overlap.shape[1]:
        raise ValueError(f"fine_level {f} does not match the batch (fine_overlap has {batch.fine_overlap.shape[1]} "
                         f"rows, level {f} has {batch.points[f].shape[1]})")
    if budget == old:
        return batch
    lengths = batch.lengths

    def rows(a, n, fill):  # a: (2, rows, ...) -> (2, n, ...); fill: scalar or per-cloud values
        return _stack_padded([a[0, :n], a[1, :n]], n, (fill, fill) if np.isscalar(fill) else fill, a.dtype)

    nc = budget[L - 1]
    k = min(nc, old[L])
    po = np.zeros((nc, nc), batch.patch_overlap.dtype)
    po[:k, :k] = batch.patch_overlap[:k, :k]
    return batch._replace(
        points=tuple(rows(batch.points[l], budget[l], 0.0) for l in range(L)),
        neighbors=tuple(rows(batch.neighbors[l], budget[l], lengths[:, l]) for l in range(L)),
        subsampling=tuple(rows(batch.subsampling[l], budget[l + 1], lengths[:, l]) for l in range(L - 1)),
        upsampling=tuple(rows(batch.upsampling[l], budget[l], lengths[:, l + 1]) for l in range(L - 1)),
        fine_overlap=rows(batch.fine_overlap, budget[f], 0.0),
        patches=rows(batch.patches, nc, lengths[:, f]),
        patch_overlap=po)


def stack_batches(batches: Sequence[Batch]) -> Batch:
    """B same-shape batches -> one Batch with a leading axis B on every field."""
    shapes = {b.budget() for b in batches}
    if len(shapes) != 1:
        raise ValueError(f"cannot stack batches of different budgets {sorted(shapes)}; group them by budget")
    fields = {}
    for name in Batch._fields:
        vals = [getattr(b, name) for b in batches]
        fields[name] = (tuple(np.stack(v) for v in zip(*vals, strict=True)) if isinstance(vals[0], tuple)
                        else np.stack(vals))
    return Batch(**fields)


# ----------------------------------------------------------------------------------------------------------
# the loader


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The visiting order of epoch ``epoch``: a permutation drawn from (seed, epoch), or 0..n-1."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng(np.random.SeedSequence([seed, epoch, 7])).permutation(n)


def _exit_with_parent(worker_index: int = 0, worker_count: int = 0, *, parent_pid: int | None = None,
                      poll_s: float = 0.5) -> None:
    """Worker-process initialiser: exit as soon as the process that started this worker (``parent_pid``, passed
    in by the parent, so a parent that died while this worker was still starting is noticed too) is gone.

    A SIGKILLed training run cannot stop its loader workers itself; without this they (and the
    multiprocessing resource tracker they keep open) would live on, each holding a few hundred MB."""

    parent = os.getppid() if parent_pid is None else parent_pid

    def watch():
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(0)

    threading.Thread(target=watch, name="gmonet-exit-with-parent", daemon=True).start()


class _LoadAt:
    """Picklable map (global position k = epoch * n + step -> Batch) for worker processes."""

    def __init__(self, source, cfg: DataConfig, training: bool, seed: int, shuffle: bool, ladder,
                 positions: _Positions | None = None):
        self.source, self.cfg, self.training, self.seed, self.shuffle, self.ladder = (
            source, cfg, training, seed, shuffle, ladder)
        self.positions = positions
        self._order: tuple[int, np.ndarray] | None = None

    def index_at(self, k: int) -> tuple[int, int]:
        n = len(self.source)
        epoch, pos = divmod(int(k), n)
        if self._order is None or self._order[0] != epoch:
            self._order = (epoch, epoch_order(n, self.seed, epoch, self.shuffle))
        return epoch, int(self._order[1][pos])

    def __call__(self, k: int) -> Batch:
        if self.positions is not None:  # k is a local ordinal
            k = self.positions.position(k)
        epoch, index = self.index_at(k)
        sample = self.source[index]
        sample = sample._replace(meta=dict(sample.meta, index=index))
        return make_batch(sample, self.cfg, training=self.training, seed=self.seed, epoch=epoch,
                          ladder=self.ladder, position=k)


class _Positions:
    """Which positions of each epoch a loader builds: within every block of ``block`` consecutive positions,
    offsets ``start .. stop-1``; a last incomplete block is skipped unless ``keep_tail``. (1, 0, 1): every
    position. Local ordinal j -> global position k = epoch * n + step, and back."""

    def __init__(self, n: int, block: int = 1, start: int = 0, stop: int = 1, keep_tail: bool = False):
        if not (block >= 1 and 0 <= start < stop <= block):
            raise ValueError(f"rows ({block}, {start}, {stop}): need 0 <= start < stop <= block")
        self.n, self.block, self.start, self.stop = int(n), int(block), int(start), int(stop)
        self.blocks = self.n // self.block
        tail = min(max(self.n % self.block - self.start, 0), self.stop - self.start) if keep_tail else 0
        self.per_epoch = self.blocks * (self.stop - self.start) + tail

    def position(self, j: int) -> int:
        epoch, r = divmod(int(j), self.per_epoch)
        b, o = divmod(r, self.stop - self.start)
        return epoch * self.n + b * self.block + self.start + o

    def ordinal(self, epoch: int, step: int) -> int:
        """The first local ordinal at or after position ``step`` of ``epoch``."""
        b, r = divmod(int(step), self.block)
        local = b * (self.stop - self.start) + min(max(r - self.start, 0), self.stop - self.start)
        return int(epoch) * self.per_epoch + min(local, self.per_epoch)


class PairLoader:
    """Deterministic, resumable, parallel iteration over a source as Batches (numpy, ready for device_put).

    Order: a permutation of the source drawn from (seed, epoch) when ``shuffle``, else 0..n-1; every random
    choice inside a pair comes from (seed, epoch, index), so the output does not depend on the workers.
    ``len(loader)`` is the number of pairs per epoch. Position = (epoch, step): ``state()`` / ``restore(state)``
    resume mid-epoch. backend: "grain" (worker processes via grain's ``mp_prefetch``; default when
    ``num_workers > 0``), "threads" (a thread pool; the neighbour search releases the GIL, numpy only partly),
    or in-process when ``num_workers == 0``. Each item is one pair's Batch (B = 1); group same-budget items with
    :func:`stack_batches` for B > 1.

    ``rows = (block, start, stop)``: build only this process's share of every global batch - of each block of
    ``block`` consecutive pairs (one global batch), the pairs ``start .. stop-1``; an incomplete last block is
    skipped (``keep_tail``: its share is kept, e.g. to split validation pairs over processes). The position
    stays global (``state()`` rounds it up to the next block), so every process saves and restores the same
    state.
    """

    def __init__(self, source, cfg: DataConfig, *, training: bool, seed: int = 0, shuffle: bool | None = None,
                 num_workers: int = 2, prefetch: int = 4, ladder: Sequence[Sequence[int]] | None = None,
                 backend: str = "grain", max_epochs: int = 1000, rows: tuple[int, int, int] | None = None,
                 keep_tail: bool = False):
        if backend not in ("grain", "threads"):
            raise ValueError(f"unknown loader backend {backend!r}; choose 'grain' or 'threads'")
        self.source, self.cfg, self.training, self.seed = source, cfg, training, seed
        self.shuffle = training if shuffle is None else shuffle
        self.num_workers, self.prefetch = max(0, int(num_workers)), max(1, int(prefetch))
        self.backend = backend
        self.ladder = tuple(tuple(c) for c in (budget_ladder(cfg) if ladder is None else ladder))
        self.max_epochs = int(max_epochs)
        self.positions = _Positions(len(source), *(rows or (1, 0, 1)), keep_tail=keep_tail)
        self.epoch, self.step = 0, 0
        self._it: Iterator[Batch] | None = None
        self._it_pos = -1

    def __len__(self) -> int:
        return len(self.source)

    def order(self, epoch: int) -> np.ndarray:
        return epoch_order(len(self.source), self.seed, epoch, self.shuffle)

    def state(self) -> dict[str, int]:
        block = self.positions.block
        return {"epoch": self.epoch, "step": -(-self.step // block) * block, "seed": self.seed}

    def restore(self, state: dict[str, Any]) -> None:
        if int(state.get("seed", self.seed)) != self.seed:
            raise ValueError(f"loader state has seed {state['seed']}, this loader uses {self.seed}")
        self.epoch, self.step = int(state["epoch"]), int(state["step"])

    def pair_at(self, k: int) -> tuple[dict[str, Any], Batch]:
        """(meta, batch) of global position ``k = epoch * n + step``, built here, as :meth:`epoch_iter` yields it
        (e.g. to rebuild pairs a checkpoint says were read but not yet used)."""
        load = _LoadAt(self.source, self.cfg, self.training, self.seed, self.shuffle, self.ladder)
        return self.source.describe(load.index_at(k)[1]), load(k)

    def at_epoch_end(self) -> bool:
        """Whether every pair of the current epoch that this loader builds has been yielded."""
        pos = self.positions
        return pos.ordinal(self.epoch, self.step) >= (self.epoch + 1) * pos.per_epoch

    def position(self) -> int:
        """Global position ``epoch * n + step - 1`` of the pair :meth:`epoch_iter` yielded last."""
        return self.epoch * len(self.source) + self.step - 1

    def _stream(self, start: int, stop: int, load: _LoadAt) -> Iterator[Batch]:
        """Batches of local ordinals start..stop-1 (:class:`_Positions`)."""
        if self.num_workers == 0:
            yield from (load(k) for k in range(start, stop))
        elif self.backend == "grain":
            import grain.python as gp  # deferred: slow, only with worker processes

            ds = gp.MapDataset.range(start, stop).map(load)
            yield from ds.to_iter_dataset(gp.ReadOptions(num_threads=0, prefetch_buffer_size=0)).mp_prefetch(
                gp.MultiprocessingOptions(num_workers=self.num_workers, per_worker_buffer_size=self.prefetch),
                worker_init_fn=functools.partial(_exit_with_parent, parent_pid=os.getpid()))
        else:
            from concurrent.futures import ThreadPoolExecutor

            # no ``with``: an abandoned generator may be closed by the garbage collector on one of the pool's own
            # threads, where shutdown(wait=True) would try to join itself (RuntimeError); when the stream runs to
            # the end every future is already done, so not waiting loses nothing
            pool = ThreadPoolExecutor(self.num_workers)
            try:
                pending = [pool.submit(load, k) for k in range(start, min(start + self.prefetch, stop))]
                for k in range(start, stop):
                    fut = pending.pop(0)
                    if k + self.prefetch < stop:
                        pending.append(pool.submit(load, k + self.prefetch))
                    yield fut.result()
            finally:
                pool.shutdown(wait=False, cancel_futures=True)

    def epoch_iter(self) -> Iterator[tuple[dict[str, Any], Batch]]:
        """Yield (meta, batch) for the rest of the current epoch, from the saved position; then epoch += 1.

        The worker pipeline persists across epochs (workers start once) as long as the position is not changed
        by ``restore``; it covers ``max_epochs`` epochs from where it was started.
        """
        n, pos = len(self.source), self.positions
        start = pos.ordinal(self.epoch, self.step)
        if self._it is None or self._it_pos != start:
            load = _LoadAt(self.source, self.cfg, self.training, self.seed, self.shuffle, self.ladder, pos)
            self._it = self._stream(start, (self.epoch + self.max_epochs) * pos.per_epoch, load)
            self._it_pos = start
        locate = _LoadAt(self.source, self.cfg, self.training, self.seed, self.shuffle, self.ladder)
        for j in range(start, (self.epoch + 1) * pos.per_epoch):
            k = pos.position(j)
            batch = next(self._it)
            self._it_pos = j + 1
            self.step = k - self.epoch * n + 1
            yield self.source.describe(locate.index_at(k)[1]), batch
        self.epoch, self.step = self.epoch + 1, 0

    def __iter__(self) -> Iterator[Batch]:
        for _, b in self.epoch_iter():
            yield b

    def close(self) -> None:
        """Stop the workers and release what they prefetched (grain hands batches over in shared memory; blocks
        still queued at exit would otherwise be reported as leaked by multiprocessing's resource tracker: 92
        blocks after one epoch of the real pairs without close, ~20 with it - the batch the caller still holds,
        whose block grain frees asynchronously when it is dropped). The position is kept: iterating again
        restarts the workers there."""
        it, self._it = self._it, None
        if it is not None:
            it.close()
            import gc

            gc.collect()  # drop the closed pipeline's arrays now, so their shared memory is unlinked

    def __enter__(self) -> PairLoader:
        from gmonet_jax import distributed

        distributed.before_abrupt_exit(self.close)  # a multi-process run that loses a peer leaves by os._exit
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def calibrate_budget_ladder(source, cfg: DataConfig, *, training: bool, seed: int = 0, num_pairs: int = 32,
                            num_classes: int = 4, margin: float = 1.1) -> tuple[tuple[int, ...], ...]:
    """A tight budget ladder for ``source``: per-level counts of up to ``num_pairs`` pairs (spread over the
    source; point limit and, when training, augmentation applied as in :func:`make_batch`), turned into size
    classes by :func:`~gmonet_jax.data.pyramid.ladder_from_counts` (+ the two fallback classes)."""

    n = len(source)
    if n == 0:
        raise ValueError("calibrate_budget_ladder: empty source")
    picks = np.unique(np.linspace(0, n - 1, min(n, num_pairs)).round().astype(int))
    need = []
    for i in picks:
        s = source[int(i)]
        rng = sample_rng(seed, 0, int(i))
        s = prepare_points(s, cfg, rng)
        if training and cfg.augment:
            s = augment_pair(s, cfg, rng)
        need.append(np.maximum(level_counts(s.ref, cfg), level_counts(s.src, cfg)))
    return ladder_from_counts(np.array(need), cfg, num_classes=num_classes, margin=margin)
