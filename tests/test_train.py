"""Training: one-step smoke run of the main command, exact resume after SIGKILL, data-parallel equivalence,
NaN guard, numpy export of a trained checkpoint."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gmonet_jax import distributed, train
from gmonet_jax.config import get_config
from gmonet_jax.data.loader import make_batch, stack_batches
from gmonet_jax.data.sources import ThreeDMatchSource
from gmonet_jax.train import grouping, loop
from tests import training_runs as tr


def _rows(workdir: Path, kind: str = "train") -> list[dict]:
    return [json.loads(r) for r in (workdir / "metrics.jsonl").read_text().splitlines()
            if r.strip() and json.loads(r)["kind"] == kind]


def test_smoke_main_command_three_steps(tiny_synthetic_root, tmp_path):
    from experiments import train_3dmatch

    wd = tmp_path / "wd"
    rc = train_3dmatch.main(["--preset", "test", "--max-steps", "3", "--data-root", str(tiny_synthetic_root),
                             "--workdir", str(wd), "--no-progress", "--workers", "0"])
    assert rc == 0
    rows = _rows(wd)
    assert [r["step"] for r in rows] == [1, 2, 3]
    for r in rows:
        assert np.isfinite(r["loss"]) and r["finite"] == 1.0
        assert r["circle_count"] > 0 and r["overlap_count"] > 0
    assert (wd / "curves.png").stat().st_size > 1000
    summary = json.loads((wd / "summary.json").read_text())
    assert summary["compiled_shapes"] <= 8
    assert any(p.name.isdigit() for p in (wd / "checkpoints" / "latest").iterdir())

    # numpy export of the trained checkpoint: same arrays, same structure, same config
    from experiments import export_numpy
    from gmonet_jax import checkpoint

    assert export_numpy.main([str(wd), str(tmp_path / "p.npz")]) == 0
    params, cfg = checkpoint.load_numpy(tmp_path / "p.npz")
    ref_params, ref_cfg, _ = checkpoint.load_checkpoint_params(wd)
    assert cfg == ref_cfg == get_config("test")
    flat, ref_flat = checkpoint.flatten_params(params), checkpoint.flatten_params(ref_params)
    assert flat.keys() == ref_flat.keys()
    for k in flat:
        np.testing.assert_array_equal(flat[k], ref_flat[k])
    with pytest.raises(SystemExit) as e:
        export_numpy.main([str(tmp_path / "nothing"), str(tmp_path / "q.npz")])
    assert e.value.code == 2


def test_resume_after_sigkill_matches_uninterrupted(uninterrupted_run, tiny_synthetic_root, tmp_path, compile_cache):
    """tests.training_runs' run killed (SIGKILL) after step 2's checkpoint, then resumed: steps 3-4 and the first
    epoch's validation equal the uninterrupted run's to 1e-5."""
    wd = tmp_path / "killed"
    args = ["--data-root", str(tiny_synthetic_root), "--workdir", str(wd)]
    env = distributed.host_device_env(compile_cache, 2)
    rc, _, err = tr.finish(tr.start_training([*args, "--kill-after-step", "2"], env))
    assert rc == -9, err[-2000:]
    assert [r["step"] for r in tr.metric_rows(wd)] == [1, 2]
    rc, _, err = tr.finish(tr.start_training([*args, "--resume"], env))
    assert rc == 0, err[-3000:]
    tr.assert_same_losses(tr.metric_rows(wd), uninterrupted_run)


def _batch_of_two_config():
    """Preset ``test`` with batch_size 2: the data-parallel and the NaN-guard tests share its compiled step."""
    cfg = get_config("test")
    return cfg.replace(train=cfg.train.replace(batch_size=2))


def _two_pair_batch(root, cfg):
    src = ThreeDMatchSource(root, "train")
    ladder = ((cfg.data.point_limit, cfg.data.point_limit, cfg.data.point_limit),)  # one class: same budget
    bs = [make_batch(src[i], cfg.data, training=False, ladder=ladder) for i in range(2)]
    return bs, stack_batches(bs)


def test_data_parallel_step_equals_single_device(tiny_synthetic_root):
    if jax.device_count() < 2:
        pytest.skip("needs XLA_FLAGS=--xla_force_host_platform_device_count=2 (set by conftest)")
    cfg = _batch_of_two_config()
    singles, batch = _two_pair_batch(tiny_synthetic_root, cfg)
    tx = train.make_optimizer(cfg.train, 10)
    state0 = train.init_state(cfg, singles[0], tx)
    mesh1 = train.data_mesh(2, devices=jax.devices()[:1])
    mesh2 = train.data_mesh(2)
    assert mesh2.devices.size == 2
    s1, (m1, _) = train.train_step(train.replicate(jax.tree.map(jnp.copy, state0), mesh1),
                                   train.shard_batch(batch, mesh1), cfg, 10)
    s2, (m2, _) = train.train_step(train.replicate(jax.tree.map(jnp.copy, state0), mesh2),
                                   train.shard_batch(batch, mesh2), cfg, 10)
    # Same math, different XLA programs (partitioned vs not): float32 reduction order differs and the iterative
    # solvers amplify it a little, so compare to 1e-3 relative rather than bitwise.
    np.testing.assert_allclose(np.asarray(m1.loss), np.asarray(m2.loss), rtol=1e-3)
    assert s2.params["encoder"] is not None
    d1 = jax.tree.leaves(jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), s1.params, state0.params))
    d2 = jax.tree.leaves(jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), s2.params, state0.params))
    # The updates (not the params, which are dominated by their initial values) must agree.
    num = sum(float(np.sum((a - b) ** 2)) for a, b in zip(d1, d2, strict=True))
    den = sum(float(np.sum(a**2)) for a in d1)
    assert den > 0 and num / den < 1e-2, (num, den)
    # and the sharded step really ran on both devices
    assert len(jax.tree.leaves(s2.params)[0].sharding.device_set) == 2


def test_nan_guard_skips_update(tiny_synthetic_root):
    cfg = _batch_of_two_config()
    singles, batch = _two_pair_batch(tiny_synthetic_root, cfg)
    tx = train.make_optimizer(cfg.train, 10)
    state = train.init_state(cfg, singles[0], tx)
    before = jax.tree.map(np.asarray, state.params)
    # A corrupt label that slipped past the host checks (the network itself ignores a NaN coordinate: its
    # neighbourhoods are built from index validity and distance tests, which NaN fails).
    bad = batch._replace(fine_overlap=batch.fine_overlap.copy())
    bad.fine_overlap[0, 0, 0] = np.nan
    mesh = train.data_mesh(2, devices=jax.devices()[:1])
    state, (_, extra) = train.train_step(train.replicate(state, mesh), train.shard_batch(bad, mesh), cfg, 10)
    assert not bool(extra["finite"])
    assert int(state.bad_steps) == 1 and int(state.step) == 1
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))


def test_gm_warmup_step_is_the_baseline_step_then_the_full_one(tiny_synthetic_root):
    """During the terms' warm-up (loss.pgm_warmup_steps, mbm_warmup_steps) the step skips the solvers and equals
    the circle + overlap baseline's; at the first step after it the graph-matching terms are back with their
    full weight."""
    cfg = _batch_of_two_config()
    cfg = cfg.replace(loss=cfg.loss.replace(pgm_warmup_steps=1, mbm_warmup_steps=1))
    base = cfg.replace(loss=cfg.loss.replace(use_pgm=False, use_mbm=False))
    singles, batch = _two_pair_batch(tiny_synthetic_root, cfg)
    tx = train.make_optimizer(cfg.train, 10)
    mesh = train.data_mesh(2, devices=jax.devices()[:1])
    start = train.init_state(cfg, singles[0], tx)
    sharded = train.shard_batch(batch, mesh)
    run = lambda c, st: train.train_step(train.replicate(jax.tree.map(jnp.copy, st), mesh), sharded, c, 10)
    warm, (m_warm, _) = run(cfg, start)
    plain, (m_plain, _) = run(base, start)
    assert float(jnp.max(m_warm.pgm)) == 0.0 and float(jnp.max(m_warm.mbm)) == 0.0
    np.testing.assert_allclose(np.asarray(m_warm.loss), np.asarray(m_plain.loss), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(warm.params), jax.tree.leaves(plain.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    _, (m_after, _) = run(cfg, warm)
    assert float(jnp.min(m_after.pgm)) > 0.0 and float(jnp.min(m_after.mbm)) > 0.0
    total = m_after.circle + m_after.pgm + m_after.mbm + m_after.overlap
    np.testing.assert_allclose(np.asarray(m_after.loss), np.asarray(total), rtol=1e-5)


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


def test_init_from_an_export_fine_tunes_those_parameters(tiny_synthetic_root, tmp_path):
    """``train_3dmatch --init-from P.npz`` trains the exported model (its stored config, its parameters), not a
    fresh one: after one step every parameter is within a few learning rates of the export."""
    import jax

    from experiments import train_3dmatch
    from gmonet_jax import checkpoint
    from gmonet_jax.model import gmonet

    cfg = get_config("test")
    start = jax.tree.map(np.asarray, gmonet.init_params(jax.random.PRNGKey(5), cfg.model))
    checkpoint.export_numpy(start, cfg, tmp_path / "start.npz")
    wd = tmp_path / "wd"
    rc = train_3dmatch.main(["--init-from", str(tmp_path / "start.npz"), "--max-steps", "1", "--data-root",
                             str(tiny_synthetic_root), "--workdir", str(wd), "--no-progress", "--workers", "0",
                             "--no-eval", "--val-rr-pairs", "0"])
    assert rc == 0
    assert json.loads((wd / "config.json").read_text())["name"] == "test"
    trained, _, _ = checkpoint.load_checkpoint_params(wd)
    moved = max(float(np.max(np.abs(np.asarray(a) - b))) for a, b in
                zip(jax.tree.leaves(trained), jax.tree.leaves(start), strict=True))
    assert 0 < moved < 10 * cfg.train.learning_rate
    with pytest.raises(SystemExit, match="drop --preset"):
        train_3dmatch.main(["--init-from", str(tmp_path / "start.npz"), "--preset", "test", "--workdir",
                            str(tmp_path / "w2")])


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_optimizer_matches_pytorch_update_rule(optimizer):
    """Three steps on a toy quadratic against the update rule of torch.optim.SGD(momentum, weight_decay) /
    torch.optim.Adam(betas, weight_decay) written out by hand (clipping off, constant learning rate)."""
    tc = get_config("test").train.replace(optimizer=optimizer, learning_rate=0.1, weight_decay=0.01, grad_clip=0.0,
                                          momentum=0.9, adam_b1=0.8, adam_b2=0.99, lr_decay=1.0)
    tx = train.make_optimizer(tc, 10)
    target = np.array([1.0, -2.0, 0.5])
    grad_fn = jax.grad(lambda p: 0.5 * jnp.sum((p["w"] - target) ** 2))
    p = {"w": jnp.zeros(3)}
    state = tx.init(p)
    w, buf, m, v = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    for t in range(1, 4):
        upd, state = tx.update(grad_fn(p), state, p)
        p = optax.apply_updates(p, upd)
        g = (w - target) + tc.weight_decay * w  # L2 decay added to the gradient, as PyTorch
        if optimizer == "sgd":
            buf = tc.momentum * buf + g
            w = w - tc.learning_rate * buf
        else:
            m = tc.adam_b1 * m + (1 - tc.adam_b1) * g
            v = tc.adam_b2 * v + (1 - tc.adam_b2) * g * g
            w = w - tc.learning_rate * (m / (1 - tc.adam_b1**t)) / (np.sqrt(v / (1 - tc.adam_b2**t)) + 1e-8)
        np.testing.assert_allclose(np.asarray(p["w"]), w, rtol=1e-5, atol=1e-6)



class _Repeat:
    """``n`` pairs of a source, cycling through its pairs (the batches are replaced by the test anyway)."""

    def __init__(self, source, n: int):
        self.source, self.n = source, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.source[i % len(self.source)]

    def describe(self, i: int) -> dict:
        return {"index": i}


def _class_grouping_run(root, pattern: list[str], monkeypatch):
    """A training run's step stream (no training) for train.grouping 'class', B = 2: the pair at position i of
    epoch e has the size class ``pattern[e][i]`` (one of "SMLX", a four-class ladder) and a tag in its points."""
    from gmonet_jax.data import loader as loader_mod
    from gmonet_jax.data.loader import PairLoader, repad_batch
    from tests.data.test_loader import _two_class_batches

    cfg, sample, (small, _) = _two_class_batches(root)
    ladder = tuple(tuple(k * n for n in small) for k in (1, 2, 3, 4))
    base = make_batch(sample, cfg, training=False, ladder=ladder)
    by_class = {c: repad_batch(base, cls + (cls[-1], base.budget()[-1]), cfg.fine_level)
                for c, cls in zip("SMLX", ladder, strict=True)}
    order = {}

    def tagged(sample, cfg, *, training, seed, epoch, ladder, position=None):
        index = sample.meta["index"]
        if epoch not in order:
            order[epoch] = list(loader_mod.epoch_order(len(pattern[0]), seed, epoch, True))
        b = by_class[pattern[epoch][order[epoch].index(index)]]
        first = b.points[0].copy()
        first[..., 0, 0] = 1000 * epoch + index
        return b._replace(points=(first, *b.points[1:]))

    monkeypatch.setattr(loader_mod, "make_batch", tagged)
    full = get_config("test")
    full = full.replace(data=cfg, train=full.train.replace(batch_size=2, grouping="class", epochs=len(pattern)))
    source = _Repeat(ThreeDMatchSource(root, "train"), len(pattern[0]))
    return loop._Run(cfg=full, workdir=None, loader=PairLoader(source, cfg, training=True, seed=0, num_workers=0,
                                                                ladder=ladder),
                     val_loader=None, ladder=ladder, mesh=None, ckpt=None, state=None, steps_per_epoch=0,
                     rows=(0, 2), primary=True, options=train.RunOptions(progress=False, log=lambda *_: None),
                     history={"best": None},
                     grouping=train.ClassGrouping(2, ladder, cfg.fine_level))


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

    run = _class_grouping_run(tiny_synthetic_root, ["SSSMMMLXS", "SMLXSSSMM"], monkeypatch)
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
    whole = _take_steps(_class_grouping_run(tiny_synthetic_root, pattern, monkeypatch))
    _assert_epoch_ends(whole)
    states = []
    for cut in range(1, len(whole)):
        first = _class_grouping_run(tiny_synthetic_root, pattern, monkeypatch)
        done = _take_steps(first, stop=cut)
        meta = json.loads(json.dumps(first.meta()))
        states.append(meta["grouping"])
        resumed = _class_grouping_run(tiny_synthetic_root, pattern, monkeypatch)
        resumed.resume_from(meta, cut)
        rest = _take_steps(resumed)
        assert [x[:3] for x in done + rest] == [x[:3] for x in whole], cut
        _assert_epoch_ends(done + rest)
        for x, y in zip(whole, done + rest, strict=True):
            np.testing.assert_array_equal(x[3], y[3])
    assert any(s["pending"] and not s["flushing"] for s in states), states  # the cuts cover every case
    assert any(s["pending"] and s["flushing"] for s in states), states


def test_epoch_end_checkpoint_waits_for_the_validation(tiny_synthetic_root, monkeypatch, tmp_path):
    """With a checkpoint every step, ``_train_epoch`` saves every step but the epoch's last (that one is saved
    after the validation: a checkpoint taken before it made a resumed run validate the epoch again and fail on
    the best checkpoint of that step, which already existed); it says whether the epoch ran out."""
    import types

    run = _class_grouping_run(tiny_synthetic_root, ["SSSMMMLX", "SMSLLMXS"], monkeypatch)
    run.cfg = run.cfg.replace(train=run.cfg.train.replace(checkpoint_every=1))
    run.state = types.SimpleNamespace(bad_steps=0)
    saved = []
    monkeypatch.setattr(loop, "train_step", lambda state, batch, cfg, n: (state, (None, None)))
    monkeypatch.setattr(loop, "shard_batch", lambda batch, mesh: batch)
    monkeypatch.setattr(loop, "metrics_to_host", lambda m, extra: {"loss": 0.0})
    monkeypatch.setattr(run, "save_periodic", lambda: saved.append(run.step))
    with open(tmp_path / "metrics.jsonl", "w") as logf:
        assert loop._train_epoch(run, logf, shapes=set(), t_start=0.0)  # epoch 1: 4 steps (2 of leftovers)
        assert saved == [1, 2, 3] and run.step == 4
        run.options = run.options.replace(max_steps=7)
        assert not loop._train_epoch(run, logf, shapes=set(), t_start=0.0)  # stopped by max_steps, one step short
        assert saved == [1, 2, 3, 5, 6, 7]


def test_val_every_validates_within_an_epoch(tiny_synthetic_root, monkeypatch, tmp_path):
    """``train.val_every`` = 2 validates after steps 2 (mid-epoch) and, at the epoch's end, in ``_end_of_epoch``
    only (not twice); 0 validates at the epoch's end only."""
    import types

    for every, expected in ((2, [2]), (0, [])):
        run = _class_grouping_run(tiny_synthetic_root, ["SSSMMMLX", "SMSLLMXS"], monkeypatch)
        run.cfg = run.cfg.replace(train=run.cfg.train.replace(val_every=every, checkpoint_every=100))
        run.state = types.SimpleNamespace(bad_steps=0)
        validated = []
        monkeypatch.setattr(loop, "train_step", lambda state, batch, cfg, n: (state, (None, None)))
        monkeypatch.setattr(loop, "shard_batch", lambda batch, mesh: batch)
        monkeypatch.setattr(loop, "metrics_to_host", lambda m, extra: {"loss": 0.0})
        monkeypatch.setattr(loop, "_validate", lambda run, logf, *, epoch, seen=validated: seen.append(run.step))
        with open(tmp_path / "metrics.jsonl", "w") as logf:
            assert loop._train_epoch(run, logf, shapes=set(), t_start=0.0)  # epoch 1: 4 steps, the 4th its last
        assert run.step == 4 and validated == expected, every


def test_val_rotated_adds_the_rotated_pairs_metrics(tiny_synthetic_root, monkeypatch, tmp_path):
    """``train.val_rotated``: the validation row carries, beside the plain metrics, the same metrics on the
    rotated copy of the pairs (``rot_*``), and the rotation reaches the network (the numbers differ)."""
    import types

    from gmonet_jax.data.loader import PairLoader
    from gmonet_jax.data.sources import RotatedSource

    cfg = get_config("test")
    src = ThreeDMatchSource(tiny_synthetic_root, "val")
    ladder = ((cfg.data.point_limit, cfg.data.point_limit, cfg.data.point_limit),)
    params = train.init_state(cfg, make_batch(src[0], cfg.data, training=False, ladder=ladder),
                              train.make_optimizer(cfg.train, 10)).params
    loaders = [PairLoader(s, cfg.data, training=False, seed=0, num_workers=0, ladder=ladder, keep_tail=True)
               for s in (src, RotatedSource(src, seed=0))]
    plain, rotated = (train.validate(params, cfg, ld, max_pairs=2) for ld in loaders)
    assert plain.keys() == rotated.keys() and plain["circle"] != rotated["circle"]

    run = types.SimpleNamespace(val_loader=loaders[0], rot_val_loader=loaders[1], state=types.SimpleNamespace(
        params=params), cfg=cfg, step=3, history={"best": None}, ckpt=types.SimpleNamespace(
        save_best=lambda *a: None), meta=lambda: {}, options=train.RunOptions(log=lambda m: None))
    monkeypatch.setattr(loop, "validate", lambda p, c, loader, rr_pairs: {"coarse_precision": 0.5 if loader is
                                                                          loaders[0] else 0.25})
    with open(tmp_path / "m.jsonl", "w") as logf:
        row = loop._validate(run, logf, epoch=0)
    assert row["coarse_precision"] == 0.5 and row["rot_coarse_precision"] == 0.25
    assert run.history["best"]["score"] == 0.5  # best_metric "rr" without registrations: the plain precision
    run.cfg = cfg.replace(train=cfg.train.replace(best_metric="rot_coarse_precision"))
    run.history = {"best": None}
    with open(tmp_path / "m.jsonl", "w") as logf:
        loop._validate(run, logf, epoch=0)
    assert run.history["best"]["score"] == 0.25
