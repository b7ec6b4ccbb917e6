"""gmonet_jax.train.loop: a three-step smoke run of the main command (and the numpy export of its checkpoint),
exact resume after SIGKILL, fine-tuning from an export, and where an epoch's checkpoint and validations fall."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gmonet_jax import distributed
from gmonet_jax.config import get_config
from gmonet_jax.train import loop
from tests import training_runs as tr
from tests.train.helpers import class_grouping_run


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


def test_warm_start_continues_the_schedule_of_an_export(uninterrupted_workdir, uninterrupted_run,
                                                       tiny_synthetic_root, tmp_path, compile_cache):
    """``--init-from P.npz --init-step export`` from the uninterrupted run's step-2 checkpoint, exported: the run
    takes steps 3 and 4 (not 1-2 again) on the same pairs with the same solver keys, so its first training row -
    the losses before any update - equals the uninterrupted run's step 3 to 1e-5; bad --init-step values refuse."""
    from experiments import export_numpy, train_3dmatch

    export = tmp_path / "p.npz"
    assert export_numpy.main([str(uninterrupted_workdir / "checkpoints" / "latest" / "2"), str(export)]) == 0
    wd = tmp_path / "warm"
    rc, out, err = tr.finish(tr.start_training(
        ["--init-from", str(export), "--init-step", "export", "--data-root", str(tiny_synthetic_root),
         "--workdir", str(wd)], distributed.host_device_env(compile_cache, 2), base=tr.TRAIN_ARGS[2:]))
    assert rc == 0, err[-3000:]
    assert "warm start at step 2" in out + err
    rows = tr.metric_rows(wd)
    assert [(r["kind"], r["step"]) for r in rows] == [("train", 3), ("val", 3), ("train", 4)]
    step3 = next(r for r in uninterrupted_run if (r["kind"], r["step"]) == ("train", 3))
    for key in tr.LOSS_KEYS:
        assert rows[0][key] == pytest.approx(step3[key], rel=1e-5, abs=1e-7), key
    with pytest.raises(SystemExit, match="needs --init-from"):
        train_3dmatch.main(["--init-step", "3", "--workdir", str(tmp_path / "w2")])
    with pytest.raises(SystemExit, match="a step number"):
        train_3dmatch.main(["--init-from", str(export), "--init-step", "soon", "--workdir", str(tmp_path / "w3")])


def test_epoch_end_checkpoint_waits_for_the_validation(tiny_synthetic_root, monkeypatch, tmp_path):
    """With a checkpoint every step, ``_train_epoch`` saves every step but the epoch's last (that one is saved
    after the validation: a checkpoint taken before it made a resumed run validate the epoch again and fail on
    the best checkpoint of that step, which already existed); it says whether the epoch ran out."""
    import types

    run = class_grouping_run(tiny_synthetic_root, ["SSSMMMLX", "SMSLLMXS"], monkeypatch)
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
        run = class_grouping_run(tiny_synthetic_root, ["SSSMMMLX", "SMSLLMXS"], monkeypatch)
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


def test_release_host_memory_gives_freed_heap_back():
    """After many small blocks are freed (as a compile leaves them) glibc keeps them resident;
    release_host_memory returns them (run in a fresh process; skipped where the C library is not glibc)."""
    import subprocess
    import sys

    pytest.importorskip("ctypes")
    code = """
import ctypes
from gmonet_jax.train.loop import _libc, release_host_memory
if _libc() is None or not hasattr(_libc(), "malloc_trim"):
    print("skip"); raise SystemExit
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
blocks = [libc.malloc(4096) for _ in range(60_000)]
for b in blocks:
    libc.memset(b, 1, 4096)
keep = libc.malloc(4096)  # above them: the heap's top cannot shrink by itself
for b in blocks:
    libc.free(b)
before = rss()
release_host_memory()
print(before - rss())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    if out[-1] == "skip":
        pytest.skip("not glibc")
    assert float(out[-1]) > 150  # MiB of the ~234 freed
