"""Hostile-but-fair input to the commands: each case gets exit status 2 and one clear line (or, for a
registration that ran and failed, status 3), loses nothing the user wrote and leaves nothing behind.

One test per defect of issue #13; each failed before its fix.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import eval_3dmatch, export_numpy, make_synthetic, register, train_3dmatch
from experiments.common import build_config
from gmonet_jax import checkpoint
from gmonet_jax.config import apply_override, check_config, config_to_dict, get_config
from gmonet_jax.errors import InputError
from gmonet_jax.geometry import make_transform, random_rotation
from tests.registration.conftest import make_pair

ROOT = Path(__file__).resolve().parents[2]


def run_main(main, argv, capsys):
    """(exit status, stderr) of a command's main; 0 when it returns."""
    try:
        out = main([str(a) for a in argv])
        code = out if isinstance(out, int) else 0
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def one_error_line(err: str, *needles: str) -> None:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])


# 1. --set values are parsed to the field's type and validated before any work -----------------------------

@pytest.mark.parametrize("text,value", [("false", False), ("FALSE", False), ("0", False), ("True", True),
                                        ("1", True), ("no", False)])
def test_set_bool_is_parsed(text, value):
    cfg = build_config("test", [f"loss.use_pgm={text}"])
    assert cfg.loss.use_pgm is value


def test_set_types_tuples_and_none():
    cfg = get_config("test")
    assert apply_override(cfg, "eval.samples=1000,250").eval.samples == (1000, 250)
    assert apply_override(cfg, "eval.samples=(500,)").eval.samples == (500,)
    assert apply_override(cfg, "eval.samples=250").eval.samples == (250,)
    assert apply_override(cfg, "data.augment_scale=none").data.augment_scale is None
    assert apply_override(cfg, "data.augment_scale=0.8,1.2").data.augment_scale == (0.8, 1.2)
    assert apply_override(cfg, "model.blocks=self,cross,self").model.blocks == ("self", "cross", "self")
    assert apply_override(cfg, "train.learning_rate=1e-3").train.learning_rate == 1e-3
    ladder = apply_override(cfg, "data.budget_ladder=((512, 256, 64), (1024, 512, 128))").data.budget_ladder
    assert ladder == ((512, 256, 64), (1024, 512, 128))
    for bad, msg in [("train.learning_rate=abc", "expected a number"), ("loss.use_pgm=maybe", "boolean"),
                     ("train.batch_size=1.5", "integer"), ("train.learning_rate=nan", "finite"),
                     ("data.augment_scale=1,2,3", "expected 2 values"), ("train.epochs=none", "integer"),
                     ("trian.epochs=3", "unknown section"), ("train.epoch=3", "no field 'epoch'")]:
        with pytest.raises(InputError, match=msg):
            apply_override(cfg, bad)


def test_config_validation_names_fields():
    cfg = get_config("test")
    for name in ("3dmatch", "kitti", "cpu_demo", "test"):
        assert check_config(get_config(name)) == []
    bad = cfg.replace(train=cfg.train.replace(batch_size=0), data=cfg.data.replace(voxel_size=-0.1))
    problems = check_config(bad)
    assert any(p.startswith("train.batch_size = 0") for p in problems)
    assert any(p.startswith("data.voxel_size = -0.1") for p in problems)


@pytest.mark.parametrize("item,needle", [
    ("train.learning_rate=abc", "--set train.learning_rate=abc: expected a number"),
    ("train.batch_size=0", "train.batch_size = 0: must be >= 1"),
    ("data.voxel_size=-1", "data.voxel_size = -1.0: must be > 0"),
])
def test_train_refuses_bad_set_before_any_work(tmp_path, capsys, item, needle):
    workdir = tmp_path / "run"
    t0 = time.perf_counter()
    code, err = run_main(train_3dmatch.main, ["--preset", "test", "--workdir", workdir, "--set", item], capsys)
    assert code == 2
    one_error_line(err, needle)
    assert not workdir.exists()  # no config.json holding the bad value
    assert time.perf_counter() - t0 < 5


# 2. an export_numpy file is a checkpoint: same outputs on a real batch --------------------------------------

@pytest.fixture(scope="module")
def real_or_synthetic_sample(tiny_synthetic_root):
    from gmonet_jax.data.sources import NpzPairSource, ThreeDMatchSource
    from gmonet_jax.paths import shared_data_dir

    shared = shared_data_dir()
    if shared is not None and (shared / "3dmatch").is_dir():
        return NpzPairSource(shared / "3dmatch")[0]
    return ThreeDMatchSource(tiny_synthetic_root, "train")[0]


@pytest.fixture(scope="module")
def test_checkpoint(tmp_path_factory, real_or_synthetic_sample):
    """An orbax workdir holding a test-preset model initialised on a real batch."""
    from gmonet_jax.data.loader import make_batch
    from gmonet_jax.model import gmonet

    cfg = get_config("test")
    batch = make_batch(real_or_synthetic_sample, cfg.data, training=False)
    params = gmonet.init(jax.random.PRNGKey(3), jax.tree.map(jnp.asarray, batch), cfg.model)
    workdir = tmp_path_factory.mktemp("ckpt")
    ck = checkpoint.Checkpointer(workdir, max_to_keep=3)
    meta = {"config": config_to_dict(cfg), "step": 7}
    ck.save(7, {"params": params, "step": jnp.array(7)}, meta)
    ck.close()
    return workdir, cfg


def test_export_round_trip_gives_the_same_model(tmp_path, capsys, test_checkpoint, real_or_synthetic_sample):
    from gmonet_jax.inference import NetworkDescriber, from_checkpoint

    workdir, cfg = test_checkpoint
    out = tmp_path / "params.npz"
    code, err = run_main(export_numpy.main, [workdir, out], capsys)
    assert code == 0, err
    params_np, cfg_np = checkpoint.load_numpy(out)
    params_ck, cfg_ck, _ = checkpoint.load_checkpoint_params(workdir)
    assert cfg_np == cfg_ck == cfg
    assert jax.tree.structure(params_np) == jax.tree.structure(params_ck)  # lists stay lists
    a = NetworkDescriber(params_ck, cfg).outputs(real_or_synthetic_sample)
    b = from_checkpoint(out).outputs(real_or_synthetic_sample)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the commands take it as --checkpoint
    describe = eval_3dmatch.model_describer(out, get_config("test"), eval_3dmatch.DEFAULT_MODEL_PROVIDER)
    desc = describe(real_or_synthetic_sample)
    assert len(desc.ref_points) > 0 and np.isfinite(desc.ref_feats).all()


def test_old_export_without_structure_still_loads(tmp_path, test_checkpoint):
    workdir, cfg = test_checkpoint
    params, _, _ = checkpoint.load_checkpoint_params(workdir)
    flat = checkpoint.flatten_params(params)
    import json

    flat[checkpoint.CONFIG_KEY] = np.array(json.dumps({"config": config_to_dict(cfg)}))
    np.savez(tmp_path / "old.npz", **flat)
    loaded, _ = checkpoint.load_numpy(tmp_path / "old.npz")
    assert jax.tree.structure(loaded) == jax.tree.structure(params)


def test_truncated_export_is_one_line(tmp_path, capsys, test_checkpoint):
    workdir, _ = test_checkpoint
    out = tmp_path / "params.npz"
    export_numpy.main([str(workdir), str(out)])
    data = out.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cut.npz: not a readable .npz export"):
        checkpoint.load_numpy(tmp_path / "cut.npz")
    src, ref, _ = make_pair(1, n=500)
    np.save(tmp_path / "s.npy", src)
    np.save(tmp_path / "r.npy", ref)
    code, err = run_main(register.main, [tmp_path / "s.npy", tmp_path / "r.npy", "--checkpoint",
                                         tmp_path / "cut.npz"], capsys)
    assert code == 2
    one_error_line(err, "cut.npz")


# 3. a failed registration is reported as failed ---------------------------------------------------------------

def test_register_unrelated_clouds_fails_with_status_3(tmp_path, capsys):
    rng = np.random.default_rng(0)
    np.save(tmp_path / "a.npy", rng.normal(size=(3000, 3)))
    np.save(tmp_path / "b.npy", rng.normal(size=(3000, 3)))
    out = tmp_path / "T.txt"
    code, err = run_main(register.main, [tmp_path / "a.npy", tmp_path / "b.npy", "--fpfh-voxel", "0.05",
                                         "--ransac-iterations", "2000", "--out", out], capsys)
    assert code == register.EXIT_FAILED
    assert "registration FAILED" in err and "Not written: --out" in err
    assert not out.exists()


# 4./5. workdirs: an earlier run is never mixed in; one run at a time -----------------------------------------

def _fake_run(workdir: Path) -> None:
    (workdir / "checkpoints" / "latest" / "40" / "state").mkdir(parents=True)
    (workdir / "metrics.jsonl").write_text('{"step": 40}\n')


def test_existing_run_is_refused_without_resume_or_overwrite(tmp_path, capsys):
    workdir = tmp_path / "run"
    _fake_run(workdir)
    code, err = run_main(train_3dmatch.main, ["--preset", "test", "--workdir", workdir, "--pairs", tmp_path], capsys)
    assert code == 2
    one_error_line(err, "holds an earlier run", "newest step 40", "--resume", "--overwrite")
    assert (workdir / "metrics.jsonl").read_text() == '{"step": 40}\n'
    assert (workdir / "checkpoints" / "latest" / "40").is_dir()
    code, err = run_main(train_3dmatch.main, ["--workdir", workdir, "--resume", "--overwrite"], capsys)
    assert code == 2 and "exclude each other" in err


def test_overwrite_deletes_the_earlier_run(tmp_path):
    workdir = tmp_path / "run"
    _fake_run(workdir)
    (workdir / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="--overwrite"):
        checkpoint.prepare_workdir(workdir, resume=False, overwrite=False)
    checkpoint.prepare_workdir(workdir, resume=False, overwrite=True, log=lambda m: None)
    assert checkpoint.previous_run(workdir) == []
    assert (workdir / "notes.txt").read_text() == "mine"  # only the run's own files go


def test_workdir_lock_refuses_a_second_run_and_dies_with_its_owner(tmp_path):
    from gmonet_jax.train import TrainData, train_and_evaluate

    workdir = tmp_path / "run"
    workdir.mkdir()
    code = textwrap.dedent(f"""
        import time
        from gmonet_jax.checkpoint import WorkdirLock
        lock = WorkdirLock({str(workdir)!r}).acquire()
        print("held", flush=True)
        time.sleep(120)
    """)
    owner = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert owner.stdout.readline().strip() == "held"
        with pytest.raises(InputError, match=rf"in use by another run \(pid {owner.pid}"):
            train_and_evaluate(get_config("test"), workdir, TrainData(None))
        assert not (workdir / "config.json").exists()
    finally:
        owner.send_signal(signal.SIGKILL)
        owner.wait()
        owner.stdout.close()
    lock = checkpoint.WorkdirLock(workdir).acquire()  # released by the kill: never stale
    lock.release()


# 6. a corrupt newest checkpoint ---------------------------------------------------------------------------

def _two_steps(root: Path):
    cfg = get_config("test")
    ck = checkpoint.Checkpointer(root, max_to_keep=3)
    state = None
    for step in (1, 2):
        state = {"step": jnp.array(step), "params": {"w": jnp.full(100, float(step)), "b": [jnp.ones(2)]}}
        ck.save(step, state, {"config": config_to_dict(cfg), "step": step})
    ck.close()
    return state


def _corrupt(step_dir: Path, how: str) -> None:
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and "d" in p.parent.name.split("/")]
    assert files
    for f in files:
        if how == "truncate":
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
        elif how == "delete":
            f.unlink()
        else:
            f.write_bytes(np.random.default_rng(0).bytes(f.stat().st_size))


@pytest.mark.parametrize("how", ["truncate", "delete", "garble"])
def test_corrupt_newest_checkpoint(tmp_path, capfd, how):
    state = _two_steps(tmp_path)
    _corrupt(tmp_path / "checkpoints" / "latest" / "2", how)
    ck = checkpoint.Checkpointer(tmp_path, max_to_keep=3)
    said = []
    restored, meta = ck.restore_latest(state, log=said.append)  # resume falls back, saying so
    ck.close()
    assert int(restored["step"]) == 1 and meta["step"] == 1
    assert len(said) == 1 and "skipping step 2" in said[0]
    with pytest.raises(InputError, match=r"step 2 .* corrupt .* intact step 1 can be used: pass .*latest/1"):
        checkpoint.load_checkpoint_params(tmp_path)
    capfd.readouterr()
    code, err = run_main(export_numpy.main, [tmp_path, tmp_path / "out.npz"], capfd)
    assert code == 2
    one_error_line(err, "step 2", "intact step 1")
    assert not (tmp_path / "out.npz").exists()


# 7./8. georeferenced coordinates and extreme outliers ------------------------------------------------------

def test_register_keeps_utm_precision(tmp_path, capsys):
    src, ref, t = make_pair(5, n=6000)
    offset = np.array([4.5e5, 5.4e6, 120.0])
    np.save(tmp_path / "src.npy", src.astype(np.float64) + offset)
    np.save(tmp_path / "ref.npy", ref.astype(np.float64) + offset)
    shift = make_transform(np.eye(3), offset)
    expected = shift @ t @ np.linalg.inv(shift)  # the same motion in the georeferenced frame
    out = tmp_path / "T.txt"
    code, err = run_main(register.main, [tmp_path / "src.npy", tmp_path / "ref.npy", "--fpfh-voxel", "0.05",
                                         "--ransac-iterations", "3000", "--out", out], capsys)
    assert code == 0, err
    est = np.loadtxt(out)
    rot_err = np.degrees(np.arccos(np.clip((np.trace(est[:3, :3].T @ expected[:3, :3]) - 1) / 2, -1, 1)))
    assert rot_err < 1.0
    moved = src.astype(np.float64) + offset
    np.testing.assert_allclose(moved @ est[:3, :3].T + est[:3, 3], moved @ expected[:3, :3].T + expected[:3, 3],
                               atol=0.05)


def test_register_drops_an_extreme_outlier(tmp_path, capsys):
    src, ref, _ = make_pair(5, n=6000)
    src = src.astype(np.float64)
    src[0] = 1e30
    np.save(tmp_path / "src.npy", src)
    np.save(tmp_path / "ref.npy", ref)
    code, err = run_main(register.main, [tmp_path / "src.npy", tmp_path / "ref.npy", "--fpfh-voxel", "0.05",
                                         "--ransac-iterations", "3000"], capsys)
    assert code == 0, err
    assert "dropped 1 of 6000 points" in err and "Traceback" not in err


# 9. loader workers exit with a killed parent ---------------------------------------------------------------

def _session_pids(sid: int) -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":  # field 6 of stat: session id
                pids.append(int(p.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_loader_workers_exit_when_the_parent_is_killed(tmp_path, tiny_synthetic_root):
    code = textwrap.dedent(f"""
        from gmonet_jax.config import get_config
        from gmonet_jax.data.loader import PairLoader
        from gmonet_jax.data.sources import ThreeDMatchSource
        src = ThreeDMatchSource({str(tiny_synthetic_root)!r}, "train")
        loader = PairLoader(src, get_config("test").data, training=True, num_workers=2)
        it = loader.epoch_iter()
        next(it)
        print("loaded", flush=True)
        import time
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "loaded"
        children = [p for p in _session_pids(proc.pid) if p != proc.pid]
        assert len(children) >= 2  # the grain workers (and multiprocessing's resource tracker)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    deadline = time.time() + 30  # workers still starting under load notice the dead parent once they run
    while _session_pids(proc.pid) and time.time() < deadline:
        time.sleep(0.25)
    left = {p: Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ")[:120] for p in _session_pids(proc.pid)
            if Path(f"/proc/{p}/cmdline").exists()}
    assert left == {}


# 10. numeric options are validated at parse time ------------------------------------------------------------

@pytest.mark.parametrize("option,value,needle", [
    ("--fpfh-voxel", "0", "argument --fpfh-voxel: must be > 0"),
    ("--ransac-iterations", "0", "argument --ransac-iterations: must be >= 1"),
    ("--ransac-n", "1", "argument --ransac-n: must be >= 3"),
    ("--ransac-distance", "-1", "argument --ransac-distance: must be"),
    ("--src-scale", "nan", "argument --src-scale: must be a finite number"),
    ("--min-fitness", "2", "argument --min-fitness: must be <= 1"),
])
def test_register_options_are_validated(tmp_path, capsys, option, value, needle):
    code, err = run_main(register.main, ["a.npy", "b.npy", option, value], capsys)
    assert code == 2 and needle in err and "Traceback" not in err


def test_eval_samples_are_validated(tmp_path, capsys):
    code, err = run_main(eval_3dmatch.main, ["--pairs", tmp_path, "--samples", "0,-3"], capsys)
    assert code == 2 and "argument --samples: every value must be >= 1" in err


# 11. one line, exit 2, for every user error -------------------------------------------------------------------

def test_malicious_pickle_is_one_line_and_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (tmp_path / "evil.pth").write_bytes(pickle.dumps(Evil()))
    np.save(tmp_path / "ref.npy", make_pair(1, n=500)[1])
    code, err = run_main(register.main, [tmp_path / "evil.pth", tmp_path / "ref.npy"], capsys)
    assert code == 2
    one_error_line(err, "evil.pth", "refusing to load global")
    assert not marker.exists()


def test_checkpoint_that_is_not_one(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "notes.txt", tmp_path / "empty"):
        code, err = run_main(eval_3dmatch.main, ["--checkpoint", bad, "--pairs", tmp_path, "--no-progress"], capsys)
        assert code == 2
        one_error_line(err, str(bad))


def test_json_into_a_folder_is_refused_before_the_work(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    code, err = run_main(eval_3dmatch.main, ["--pairs", tmp_path / "nowhere", "--json", tmp_path / "out"], capsys)
    assert code == 2
    one_error_line(err, "--json", "is a folder")


def test_workdir_under_a_file(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    code, err = run_main(train_3dmatch.main, ["--preset", "test", "--workdir", tmp_path / "file" / "run"], capsys)
    assert code == 2
    one_error_line(err, "--workdir", "is a file")
    if Path("/sys/kernel").is_dir():  # sysfs: read-only for root too
        code, err = run_main(train_3dmatch.main, ["--preset", "test", "--workdir", "/sys/gmonet_run"], capsys)
        assert code == 2
        one_error_line(err, "--workdir", "not a writable folder")


def test_resume_with_another_preset_is_one_line(tmp_path, test_checkpoint):
    from gmonet_jax.train import RunOptions, TrainData, train_and_evaluate

    workdir, _ = test_checkpoint
    import shutil

    run = tmp_path / "run"
    shutil.copytree(workdir, run)
    with pytest.raises(InputError, match=r"--resume: the checkpoint .* is preset 'test' .* \(preset 'cpu_demo'\)"):
        train_and_evaluate(get_config("cpu_demo"), run, TrainData(None), RunOptions(resume=True))


def test_empty_files_and_empty_metadata(tmp_path, capsys):
    (tmp_path / "empty.npy").write_bytes(b"")
    np.save(tmp_path / "none.npy", np.zeros((0, 3)))
    np.save(tmp_path / "ref.npy", make_pair(1, n=500)[1])
    for name, needle in (("empty.npy", "empty file"), ("none.npy", "0 valid points")):
        code, err = run_main(register.main, [tmp_path / name, tmp_path / "ref.npy"], capsys)
        assert code == 2
        one_error_line(err, name, needle)
    root = tmp_path / "root"
    (root / "data").mkdir(parents=True)
    (root / "metadata").mkdir()
    for split in ("train", "val"):
        (root / "metadata" / f"{split}.pkl").write_bytes(pickle.dumps([]))
    code, err = run_main(train_3dmatch.main, ["--data-root", root, "--preset", "test", "--workdir",
                                              tmp_path / "w"], capsys)
    assert code == 2
    one_error_line(err, "lists no training pairs")


# 12. messages that name the real problem ----------------------------------------------------------------------

def test_messages_name_the_real_problem(tmp_path, capsys):
    src, ref, _ = make_pair(2, n=2000)
    np.save(tmp_path / "two.npy", src[:2])
    np.save(tmp_path / "ref.npy", ref)
    code, err = run_main(register.main, [tmp_path / "two.npy", tmp_path / "ref.npy"], capsys)
    assert code == 2 and "scale" not in err
    one_error_line(err, "two.npy has 2 valid point", "at least 10")
    code, err = run_main(register.main, [tmp_path, tmp_path / "ref.npy"], capsys)
    assert code == 2
    one_error_line(err, "is a folder", ".xyz")
    (tmp_path / "cloud.e57").write_text("x")
    code, err = run_main(register.main, [tmp_path / "cloud.e57", tmp_path / "ref.npy"], capsys)
    assert code == 2
    one_error_line(err, "unsupported point cloud extension", ".xyz")


# 13. leftovers of a killed generator; a dataset of another seed -----------------------------------------------

TINY = ["--scenes", "1", "--val-scenes", "0", "--test-scenes", "1", "--fragments", "4", "--frames", "2",
        "--image-size", "48", "32", "--max-pairs", "2", "--no-progress"]


def test_make_synthetic_cleans_up_and_refuses_another_seed(tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".synth.partial-{dead.pid}-abc"
    (stale / "data").mkdir(parents=True)
    (stale / "data" / "big.npy").write_bytes(b"0" * 1000)
    out = tmp_path / "synth"
    code, err = run_main(make_synthetic.main, ["--out", out, "--seed", "3", *TINY], capsys)
    assert code == 0, err
    assert not stale.exists() and f"removed {stale}" in err
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    before = sorted(p.name for p in (out / "data").rglob("*"))
    code, err = run_main(make_synthetic.main, ["--out", out, "--seed", "4", *TINY], capsys)
    assert code == 2
    one_error_line(err, "other settings", "seed: 3 there, 4 asked", "--overwrite")
    assert sorted(p.name for p in (out / "data").rglob("*")) == before
    code, err = run_main(make_synthetic.main, ["--out", out, "--seed", "4", "--overwrite", *TINY], capsys)
    assert code == 0, err
    import json

    assert json.loads((out / "synthetic_info.json").read_text())["config"]["seed"] == 4
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_rotation_helpers_are_consistent():
    """The uncentring used by register maps a transform estimated on offset-centred clouds back exactly."""
    from gmonet_jax.registration.units import uncentre_transform

    rng = np.random.default_rng(0)
    t = make_transform(random_rotation(rng), rng.normal(size=3))
    o = np.array([4.5e5, 5.4e6, 120.0])
    pts = rng.normal(size=(10, 3)) + o
    centred = (pts - o) @ t[:3, :3].T + t[:3, 3] + o
    full = uncentre_transform(t, o)
    np.testing.assert_allclose(pts @ full[:3, :3].T + full[:3, 3], centred, atol=1e-6)
