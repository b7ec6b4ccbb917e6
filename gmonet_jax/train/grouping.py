"""How the loader's single pairs become steps of ``train.batch_size`` pairs of one padding budget:
``train.grouping = "class"`` (:class:`ClassGrouping`, resumable) or ``"sequential"`` (:func:`group_sequential`,
what several processes use)."""

from __future__ import annotations

from typing import Any

import numpy as np
from jax.experimental import multihost_utils

from gmonet_jax import distributed
from gmonet_jax.data.batch import Batch
from gmonet_jax.data.loader import repad_batch, stack_batches
from gmonet_jax.data.pyramid import choose_budget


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


def group_sequential(items, share: int, ladder, fine_level: int = 0):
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
