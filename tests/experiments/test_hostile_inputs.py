"""The second hostile-input round (issue: "LGR reports wrong answers as success; the torch reader trusts sizes"):
the commands' side - outputs that cannot be written, est.log folders in the way, Ctrl-C during training, the
local launcher after a peer was killed. (The acceptance test: tests/registration/test_acceptance.py,
tests/test_api.py; the API's arguments: tests/test_arguments.py; the torch reader: tests/test_torch_checkpoint.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import eval_3dmatch
from experiments.common import write_output
from tests.experiments.test_bad_inputs import one_error_line, run_main
from tests.registration.conftest import make_pair

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def npz_pairs(tmp_path):
    """Two synthetic pairs in the npz pair layout (scene 'room')."""
    folder = tmp_path / "pairs"
    folder.mkdir()
    for k in range(2):
        src, ref, t = make_pair(k, n=1500)
        np.savez(folder / f"room__{k}__{k + 10}.npz", src=src, ref=ref, transform=t, scene="room", ref_id=k,
                 src_id=k + 10, benchmark="3DMatch")
    return folder


def _eval_args(pairs, *more):
    return ["--features", "fpfh", "--fpfh-voxel", "0.05", "--pairs", pairs, "--samples", "500",
            "--ransac-iterations", "2000", "--no-progress", "--missing-gt-info", "rmse", *more]


def _full_disk(monkeypatch, name: str):
    """Writing a file called ``name`` fails as on a full disk (ENOSPC carries no file name of its own)."""
    real = Path.write_text

    def write_text(self, *a, **k):
        if name in self.name:
            raise OSError(28, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", write_text)


def test_a_full_disk_names_the_file_and_keeps_the_results(npz_pairs, tmp_path, capsys, monkeypatch):
    out = tmp_path / "res.json"
    _full_disk(monkeypatch, "res.json")
    try:
        eval_3dmatch.main([str(a) for a in _eval_args(npz_pairs, "--json", out)])
        code = 0
    except SystemExit as e:
        code = e.code
    captured = capsys.readouterr()
    assert code == 2 and not out.exists()
    one_error_line(captured.err, "--json", str(out), "No space left on device")
    printed = captured.out[captured.out.index("{"):]
    assert len(json.loads(printed)["per_pair"]) == 2  # the results were printed, not lost


def test_write_output_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "T.txt"
    write_output(path, "old\n", "--out")
    _full_disk(monkeypatch, ".T.txt.tmp")
    with pytest.raises(SystemExit, match=r"--out .*T.txt: could not write the file \(No space left on device\)"):
        write_output(path, "new\n", "--out")
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["T.txt"]


def test_est_log_scene_folder_in_the_way_is_refused_before_the_work(npz_pairs, tmp_path, capsys, monkeypatch):
    (tmp_path / "est").mkdir()
    (tmp_path / "est" / "room").write_text("a file where the scene's folder goes")
    import gmonet_jax.registration as registration_package

    def no_evaluation(*_a, **_k):
        raise AssertionError("the evaluation ran although its est.log folder was in the way")

    monkeypatch.setattr(registration_package, "evaluate", no_evaluation)
    code, err = run_main(eval_3dmatch.main, _eval_args(npz_pairs, "--est-log", tmp_path / "est"), capsys)
    assert code == 2
    one_error_line(err, "--est-log", "room is a file")


def test_est_log_write_errors_name_the_file(tmp_path, monkeypatch):
    from gmonet_jax.registration.evaluate import EvalReport
    from gmonet_jax.registration.metrics import PairResult

    rec = PairResult("room", 0, 1, True, True, 0.0, 0.0, 1.0, "rmse", 0.0, transform=tuple(map(tuple, np.eye(4))))
    report = EvalReport("3DMatch", "fpfh", (500,), (0,), ["room 0 1"], {(500, 0): [rec]}, {}, 0.0)
    _full_disk(monkeypatch, "est.log")
    with pytest.raises(OSError) as e:
        report.write_est_logs(tmp_path / "est", 500, 0)
    assert e.value.filename == str(tmp_path / "est" / "room" / "est.log")


def test_ctrl_c_during_training_is_one_line(tiny_synthetic_root, compile_cache, tmp_path):
    """SIGINT after the first checkpoint: exit 130, one line naming the step, the checkpoint and --resume; the
    checkpoint restores (--resume goes on)."""
    from tests import training_runs as tr

    wd = tmp_path / "run"
    # a run far longer than the wait, so that the signal always lands mid-run (with a warm compile cache the
    # short run of TRAIN_ARGS could end before it, exit 0)
    proc = tr.start_training(["--data-root", str(tiny_synthetic_root), "--workdir", str(wd), "--set",
                              "train.checkpoint_every=1", "--max-steps", "100000", "--epochs", "100000"],
                             compile_cache)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if (wd / "metrics.jsonl").is_file() and '"step": 2' in (wd / "metrics.jsonl").read_text():
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        rc, _, err = tr.finish(proc, timeout=300)
    finally:  # a run that ignored the signal must not outlive the test
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert rc == 130, err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("warning")]
    assert "Traceback" not in err and len(lines) == 1, err[-2000:]
    assert "interrupted at step" in lines[0] and "--resume" in lines[0] and str(wd) in lines[0]
    saved = int(lines[0].split("last checkpoint is step ")[1].split()[0])
    assert (wd / "checkpoints" / "latest" / str(saved)).is_dir()


def test_the_launcher_reports_a_killed_peer_as_status_3(tmp_path):
    """A copy killed by a signal (kill -9) is a lost peer: the launcher exits 3, the documented status, not 137."""
    from gmonet_jax import distributed

    script = tmp_path / "copy.py"
    script.write_text("import os, signal, sys, time\n"
                      "i = int(sys.argv[sys.argv.index('--process-id') + 1])\n"
                      "if i == 1:\n    os.kill(os.getpid(), signal.SIGKILL)\n"
                      "time.sleep(30)\n")
    logs: list[str] = []
    code = distributed.launch_local(2, "copy", [], grace_s=2.0, log=logs.append, cwd=tmp_path,
                                    env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert code == distributed.PEER_LOST_EXIT == 3
    assert any("killed by signal 9" in m for m in logs), logs


def test_interrupted_launcher_children_leave_no_shared_memory_warnings(tmp_path):
    """Survivors stopped by the launcher exit through Python (SIGTERM -> SystemExit), so a loader's shared memory
    is released rather than reported as leaked, line after line."""
    script = tmp_path / "copy.py"
    script.write_text(
        "import os, signal, sys, time\n"
        "from multiprocessing import shared_memory\n"
        "from gmonet_jax import distributed\n"
        "distributed.stop_on_sigterm()\n"
        "i = int(sys.argv[sys.argv.index('--process-id') + 1])\n"
        "if i == 1:\n    time.sleep(1); os.kill(os.getpid(), signal.SIGKILL)\n"
        "blocks = [shared_memory.SharedMemory(create=True, size=4096) for _ in range(20)]\n"
        "try:\n    time.sleep(60)\n"
        "finally:\n    [(b.close(), b.unlink()) for b in blocks]\n")
    path = str(tmp_path) + os.pathsep + str(ROOT)
    proc = subprocess.run([sys.executable, "-c", "import os, sys; from gmonet_jax import distributed; "
                           f"sys.exit(distributed.launch_local(2, 'copy', [], grace_s=10.0, cwd={str(tmp_path)!r}, "
                           f"env={{**os.environ, 'PYTHONPATH': {path!r}}}))"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "leaked shared_memory" not in proc.stderr, proc.stderr[-2000:]
