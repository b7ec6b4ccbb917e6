"""The loader is deterministic, resumable and bounded; batches stack, re-pad and split over processes."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from gmonet_jax.config import get_config
from gmonet_jax.data.loader import PairLoader, _Positions, make_batch, stack_batches
from gmonet_jax.data.sources import ListSource
from tests.data.test_augment import _exact_pair


def _source(n=6, seed=0):
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(n):
        s = _exact_pair(rng, n=int(rng.integers(300, 900)))
        samples.append(s._replace(meta=dict(s.meta, ref_id=i)))
    return ListSource(samples)


def _key(b):
    return (b.budget(), b.points[0].tobytes(), b.corr.tobytes(), b.transform.tobytes())


def test_loader_deterministic_resumable_and_bounded():
    cfg = get_config("test").data.replace(voxel_size=0.05)
    src = _source()
    full = [(m["ref_id"], _key(b)) for m, b in PairLoader(src, cfg, training=True, seed=4, num_workers=0)
            .epoch_iter()]
    again = [(m["ref_id"], _key(b)) for m, b in
             PairLoader(src, cfg, training=True, seed=4, num_workers=2, backend="threads").epoch_iter()]
    assert again == full  # same order and content with worker threads
    assert sorted(k for k, _ in full) == list(range(6)) and [k for k, _ in full] != list(range(6))
    # resume mid-epoch from a saved state
    loader = PairLoader(src, cfg, training=True, seed=4, num_workers=2, backend="threads")
    it = loader.epoch_iter()
    head = [(m["ref_id"], _key(b)) for m, b in (next(it), next(it))]
    state = loader.state()
    assert state["step"] == 2 and len(loader) == 6
    resumed = PairLoader(src, cfg, training=True, seed=4, num_workers=1, backend="threads")
    resumed.restore(state)
    tail = [(m["ref_id"], _key(b)) for m, b in resumed.epoch_iter()]
    assert head + tail == full
    assert resumed.state() == {"epoch": 1, "step": 0, "seed": 4}
    # the next epoch differs (new order / augmentation)
    nxt = [(m["ref_id"], _key(b)) for m, b in resumed.epoch_iter()]
    assert nxt != full
    with pytest.raises(ValueError, match="seed"):
        PairLoader(src, cfg, training=True, seed=5).restore(state)
    # close() mid-epoch stops the workers and keeps the position; iterating again restarts them there
    with PairLoader(src, cfg, training=True, seed=4, num_workers=2, backend="threads") as loader:
        it = loader.epoch_iter()
        head = [(m["ref_id"], _key(b)) for m, b in (next(it), next(it), next(it))]
        loader.close()
        assert loader._it is None and loader.state()["step"] == 3
        assert head + [(m["ref_id"], _key(b)) for m, b in loader.epoch_iter()] == full


@pytest.mark.slow
def test_grain_worker_processes_match_in_process():
    """grain worker processes (slow: each worker process starts Python and imports the package)."""
    cfg = get_config("test").data.replace(voxel_size=0.05)
    src = _source()
    want = [(m["ref_id"], _key(b)) for m, b in PairLoader(src, cfg, training=True, seed=4, num_workers=0)
            .epoch_iter()]
    loader = PairLoader(src, cfg, training=True, seed=4, num_workers=2, backend="grain")
    assert [(m["ref_id"], _key(b)) for m, b in loader.epoch_iter()] == want
    loader.restore({"epoch": 0, "step": 4, "seed": 4})
    assert [(m["ref_id"], _key(b)) for m, b in loader.epoch_iter()] == want[4:]
    loader.close()


def test_distinct_shapes_bounded_on_real_pairs(real_3dmatch):
    from gmonet_jax.data.pyramid import budget_ladder
    from gmonet_jax.data.sources import NpzPairSource

    src = NpzPairSource(real_3dmatch)
    for preset in ("cpu_demo",):
        cfg = get_config(preset).data
        shapes = set()
        for epoch in range(2):
            for i in range(0, len(src), 2):
                s = src[i]
                b = make_batch(s._replace(meta=dict(s.meta, index=i)), cfg, training=True, seed=0, epoch=epoch)
                shapes.add(b.budget())
                assert (b.lengths <= np.array(b.budget()[: cfg.num_stages])).all()
                for l, nb in enumerate(b.neighbors):
                    assert (nb <= b.lengths[:, l, None, None]).all()
        assert len(shapes) <= len(budget_ladder(cfg)) <= 8


def test_stack_batches_and_mismatch():
    cfg = get_config("test").data.replace(voxel_size=0.05, budget_ladder=((1024, 1024, 1024),))
    src = _source(2)
    b0, b1 = (make_batch(src[i], cfg, training=False) for i in range(2))
    st = stack_batches([b0, b1])
    assert st.points[0].shape == (2, 2, 1024, 3) and st.lengths.shape == (2, 2, 3)
    other = make_batch(src[0], cfg.replace(budget_ladder=((2048, 1024, 1024),)), training=False)
    with pytest.raises(ValueError, match="different budgets"):
        stack_batches([b0, other])


def test_voxelize_input_option(real_3dmatch):
    from gmonet_jax.data.pyramid import grid_subsample
    from gmonet_jax.data.sources import NpzPairSource

    s = NpzPairSource(real_3dmatch)[0]
    cfg = get_config("3dmatch").data.replace(voxel_size=0.05, voxelize_input=True, neighbor_limits=(40,) * 4)
    b = make_batch(s, cfg, training=False)
    assert b.lengths[0, 0] == len(grid_subsample(s.ref, 0.05)) < len(s.ref)
    assert b.lengths[0, 1] == len(grid_subsample(grid_subsample(s.ref, 0.05), 0.1))


def test_eval_batches_repeat_across_epochs():
    cfg = get_config("test").data.replace(voxel_size=0.05, point_limit=400)
    src = _source(3)
    loader = PairLoader(src, cfg, training=False, seed=1, num_workers=0)
    first = [_key(b) for b in loader]
    second = [_key(b) for b in loader]
    assert first == second and loader.epoch == 2
    train = PairLoader(src, cfg, training=True, seed=1, num_workers=0)
    assert [_key(b) for b in train] != [_key(b) for b in train]


def _two_class_batches(root):
    """One synthetic pair built at its own (tight) class and at the catch-all class of a 2-class ladder."""
    from gmonet_jax.data.pyramid import level_counts
    from gmonet_jax.data.sources import ThreeDMatchSource

    cfg = get_config("test").data
    sample = ThreeDMatchSource(root, "train")[0]
    need = np.max([level_counts(sample.src, cfg), level_counts(sample.ref, cfg)], axis=0)
    small = tuple(int(n) + 8 for n in need)
    big = tuple(2 * s for s in small)
    return cfg, sample, (small, big)


def test_repad_batch_equals_building_at_the_larger_budget(tiny_synthetic_root):
    from gmonet_jax.data.loader import repad_batch

    cfg, sample, (small, big) = _two_class_batches(tiny_synthetic_root)
    a = make_batch(sample, cfg, training=False, ladder=(small, big))
    b = make_batch(sample, cfg, training=False, ladder=(big,))
    assert a.budget()[: cfg.num_stages] == small and b.budget()[: cfg.num_stages] == big
    r = repad_batch(a, b.budget(), cfg.fine_level)
    assert r.budget() == b.budget()
    for name, x, y in zip(r._fields, r, b, strict=True):
        for u, v in zip(x if isinstance(x, tuple) else (x,), y if isinstance(y, tuple) else (y,), strict=True):
            np.testing.assert_array_equal(u, v, err_msg=name)
    # and back: cutting padding rows gives the tight build
    back = repad_batch(b, a.budget(), cfg.fine_level)
    for name, x, y in zip(back._fields, back, a, strict=True):
        for u, v in zip(x if isinstance(x, tuple) else (x,), y if isinstance(y, tuple) else (y,), strict=True):
            np.testing.assert_array_equal(u, v, err_msg=name)
    with pytest.raises(ValueError, match="real per-level counts"):
        repad_batch(b, tuple(s // 2 for s in a.budget()[:-1]) + a.budget()[-1:], cfg.fine_level)
    with pytest.raises(ValueError, match="fine_level"):
        repad_batch(a, b.budget(), cfg.num_stages - 1 if cfg.fine_level == 0 else 0)


def test_process_shares_cover_every_batch_once_and_round_trip():
    """PairLoader(rows=...): the shares of P processes tile each epoch's full global batches exactly (and, with
    keep_tail, the incomplete last one too); ordinal <-> position round-trips, so a restored position resumes
    at the right pair on every process."""
    for n in (7, 8, 9):
        for batch in (1, 2, 3, 4):
            for procs in (p for p in range(1, batch + 1) if batch % p == 0):
                share = batch // procs
                for keep_tail in (False, True):
                    seen = []
                    for p in range(procs):
                        pos = _Positions(n, batch, p * share, (p + 1) * share, keep_tail)
                        ks = [pos.position(j) for j in range(2 * pos.per_epoch)]
                        assert all(pos.ordinal(*divmod(k, n)) == j for j, k in enumerate(ks))
                        seen += ks
                    per_epoch = n if keep_tail else (n // batch) * batch
                    assert sorted(seen) == [e * n + i for e in range(2) for i in range(per_epoch)]


def test_pairs_that_share_a_cloud_build_its_pyramid_once_and_give_the_same_batches(monkeypatch):
    """``make_batch(clouds=...)``, the rotation search's path: the reference, the same in every turned pair, is
    built once and the only one kept; every batch equals the one built without the dict."""
    from gmonet_jax.data import loader as loader_mod
    from gmonet_jax.data.sources import turn_source
    from gmonet_jax.geometry import rotation_group

    cfg = get_config("test").data.replace(voxel_size=0.05, point_limit=400)
    sample = _exact_pair(np.random.default_rng(3), n=700)
    turned = [turn_source(sample, r)[0] for r in rotation_group(24)[:4]]
    plain = [make_batch(s, cfg, training=False) for s in turned]
    built = []
    real_build = loader_mod.build_pyramid
    monkeypatch.setattr(loader_mod, "build_pyramid", lambda pts, c, name: built.append(name) or real_build(
        pts, c, name=name))
    clouds: dict = {}
    shared = [make_batch(s, cfg, training=False, clouds=clouds) for s in turned]
    # only the shared reference is kept: the turned sources are never built twice
    assert sum("(ref)" in n for n in built) == 1 and sum("(src)" in n for n in built) == 4 and len(clouds) == 1
    for a, b in zip(plain, shared, strict=True):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)
