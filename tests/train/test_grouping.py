"""gmonet_jax.train.grouping: steps of one budget class with the leftovers kept, sequential steps, and a class
grouping that resumes with its pending pairs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from gmonet_jax.data.loader import make_batch
from gmonet_jax.train import grouping
from tests.train.helpers import class_grouping_run


def test_group_keeps_leftover_pairs_at_a_ladder_class(tiny_synthetic_root):
    """B = 2 with two budget classes: full groups per class, then the leftovers of both classes in one step
    re-padded to a ladder class that holds them; a single leftover pair is dropped."""
    from gmonet_jax.data.loader import repad_batch
    from tests.data.test_loader import _two_class_batches

    cfg, sample, (small, big) = _two_class_batches(tiny_synthetic_root)
    a = make_batch(sample, cfg, training=False, ladder=(small, big))
    b = repad_batch(a, big + (big[-1], a.budget()[-1]), cfg.fine_level)
    items = [(i, x) for i, x in enumerate([a, b, a, b, a, b])]  # 3 small, 3 big pairs
    steps = list(grouping._group(iter(items), 2, (small, big), cfg.fine_level))
    assert [m for m, _ in steps] == [[0, 2], [1, 3], [4, 5]]  # 4 (small) and 5 (big) share the last step
    # ... at the first class that holds both (b is a padded copy of a, so that is the small one)
    assert [s.budget()[: cfg.num_stages] for _, s in steps] == [small, big, small]
    assert all(s.points[0].shape[0] == 2 for _, s in steps)
    # without a ladder (the old behaviour) the leftovers 4 and 5 were lost
    assert [m for m, _ in grouping._group(iter(items), 2)] == [[0, 2], [1, 3]]
    # one leftover pair cannot fill a step: dropped
    assert [m for m, _ in grouping._group(iter(items[:5]), 2, (small, big), cfg.fine_level)] == [[0, 2], [1, 3]]


def _take_steps(run, stop=None) -> list:
    """(epoch, pair positions, budget, points, epoch_ends_here) of every step until the last epoch ends or
    ``stop`` steps."""
    out = []
    while run.loader.epoch < run.cfg.train.epochs:
        epoch = run.loader.epoch
        for metas, b in run.steps():
            out.append((epoch, [m["index"] for m in metas], b.budget(), b.points[0], run.epoch_ends_here()))
            if stop is not None and len(out) == stop:
                return out
    return out


def _assert_epoch_ends(steps: list) -> None:
    """``epoch_ends_here`` is true at the last step of each epoch and only there (where the periodic checkpoint
    must wait for the validation)."""
    last = [i == len(steps) - 1 or steps[i + 1][0] != s[0] for i, s in enumerate(steps)]
    assert [s[4] for s in steps] == last


def test_sequential_grouping_knows_the_last_step_of_an_epoch(tiny_synthetic_root, monkeypatch):
    """train.grouping 'sequential', B = 2, 9 pairs: 4 steps an epoch (the ninth pair waits for no step)."""
    from gmonet_jax.data.loader import PairLoader

    run = class_grouping_run(tiny_synthetic_root, ["SSSMMMLXS", "SMLXSSSMM"], monkeypatch)
    run = dataclasses.replace(run, grouping=None, loader=PairLoader(run.loader.source, run.cfg.data, training=True,
                                                                    seed=0, num_workers=0, ladder=run.ladder,
                                                                    rows=(2, 0, 2)))
    steps = _take_steps(run)
    assert [s[0] for s in steps] == [0] * 4 + [1] * 4
    _assert_epoch_ends(steps)


@pytest.mark.parametrize("pattern", [
    ["SSSMMMLX", "SMSLLMXS"],  # a pair pending across steps; two leftover steps; a leftover step next epoch
    ["SSSMMMLXS", "SMLXSSSMM"],  # odd epochs: a leftover step and a dropped pair in each
], ids=["even", "odd"])
def test_class_grouping_resumes_with_its_pending_pairs(tiny_synthetic_root, monkeypatch, pattern):
    """train.grouping 'class', B = 2, four size classes: a run cut after any step and resumed from its checkpoint
    meta (a JSON round trip) takes the same steps as an uninterrupted one - the same pairs at the same budgets,
    in the same epochs - also when the cut falls between an epoch's leftover steps or before its dropped pair."""
    whole = _take_steps(class_grouping_run(tiny_synthetic_root, pattern, monkeypatch))
    _assert_epoch_ends(whole)
    states = []
    for cut in range(1, len(whole)):
        first = class_grouping_run(tiny_synthetic_root, pattern, monkeypatch)
        done = _take_steps(first, stop=cut)
        meta = json.loads(json.dumps(first.meta()))
        states.append(meta["grouping"])
        resumed = class_grouping_run(tiny_synthetic_root, pattern, monkeypatch)
        resumed.resume_from(meta, cut)
        rest = _take_steps(resumed)
        assert [x[:3] for x in done + rest] == [x[:3] for x in whole], cut
        _assert_epoch_ends(done + rest)
        for x, y in zip(whole, done + rest, strict=True):
            np.testing.assert_array_equal(x[3], y[3])
    assert any(s["pending"] and not s["flushing"] for s in states), states  # the cuts cover every case
    assert any(s["pending"] and s["flushing"] for s in states), states
