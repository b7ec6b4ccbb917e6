"""gmonet_jax.distributed, experiments.distributed_check and the multi-process training and evaluation commands:
real local processes on JAX's multi-process runtime (gloo collectives on CPU) - the same losses as one process
with as many devices, a killed process that must not leave the other hanging, exact resume, evaluation that
equals one process's, and clear errors."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import distributed_check
from gmonet_jax import distributed
from gmonet_jax.errors import InputError
from tests import training_runs as tr


def _run(*args, timeout=180):
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "experiments.distributed_check", *args], capture_output=True,
                       text=True, timeout=timeout)
    return p, time.monotonic() - t


def test_two_local_processes_build_one_global_array():
    p, _ = _run("--local-processes", "2", "--rows", "3")
    assert p.returncode == 0, p.stderr[-2000:]
    # process i contributes 3 rows x 3 values of i + 1: (1 + 2) x 9 = 27
    assert "2 processes, 2 devices (cpu)" in p.stdout and "sum 27, expected 27 -> ok" in p.stdout


def test_two_processes_write_the_periodic_and_best_checkpoint_of_one_step(tmp_path):
    """Orbax names its cross-process barriers after the step folder: two managers saving one step at once (the end
    of an epoch) must not share a barrier (that failed every fresh two-process run at its first epoch's end)."""
    p, _ = _run("--local-processes", "2", "--rows", "2", "--checkpoint", str(tmp_path))
    assert p.returncode == 0, p.stderr[-3000:]
    assert "written by 2 processes, restored sum 18 -> ok" in p.stdout
    assert (tmp_path / "checkpoints" / "latest" / "1").is_dir() and (tmp_path / "checkpoints" / "best" / "1").is_dir()


def test_a_failing_process_stops_the_other_in_bounded_time():
    p, seconds = _run("--local-processes", "2", "--fail-process", "1", timeout=120)
    assert p.returncode != 0
    assert "process 1: failing on purpose" in p.stderr
    assert seconds < 90  # the shutdown barrier times out after 10 s; nothing waits for the 300 s defaults


def test_bad_options_are_named(capsys):
    for argv, message in (
            (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"], "--process-id 2"),
            (["--coordinator", "127.0.0.1:1234"], "missing --num-processes, --process-id"),
            (["--coordinator", "hostonly", "--num-processes", "2", "--process-id", "0"], "HOST:PORT")):
        with pytest.raises(SystemExit) as e:
            distributed_check.main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(InputError, match="--local-processes 0"):
        distributed.launch_local(0, "experiments.distributed_check", [])


def test_no_options_outside_a_cluster_is_one_process(monkeypatch):
    for var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "JAX_COORDINATOR_ADDRESS"):
        monkeypatch.delenv(var, raising=False)
    assert distributed.initialize() == (0, 1)
    assert distributed.parse_coordinator("10.0.0.1:29500") == ("10.0.0.1", 29500)


# ----------------------------------------------------------------------------------------------------------
# Training and evaluation on two real processes (gloo collectives on CPU)

REPO = Path(__file__).resolve().parents[1]


def test_two_processes_train_like_one_process_and_survive_a_kill(uninterrupted_run, tiny_synthetic_root,
                                                                 compile_cache, tmp_path):
    """2 processes x 1 CPU device against 1 process x 2 devices (tests.training_runs; same seed, global batch 2):
    steps 1-2 from two processes started by hand, of which process 1 is killed after step 2's checkpoint - process
    0 must stop by itself, quickly - then steps 3-4 and the first epoch's validation from ``--resume
    --local-processes 2``. Every row of the one metrics.jsonl equals the reference's to 1e-5. (One pair of runs
    checks both the equality and the resume: each training run costs about a minute of CI.)"""
    wd = tmp_path / "killed"
    port = distributed.free_port()
    args = ["--data-root", str(tiny_synthetic_root), "--workdir", str(wd), "--kill-after-step", "2", "--kill-process",
            "1", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    env = distributed.host_device_env(compile_cache, None)
    procs = [tr.start_training(args + ["--process-id", str(i)], env) for i in range(2)]
    rc1, _, _ = tr.finish(procs[1])
    assert rc1 == -9  # process 1 killed itself after step 2's checkpoint
    t_kill = time.monotonic()
    rc0, _, err0 = tr.finish(procs[0], timeout=120)
    assert rc0 == distributed.PEER_LOST_EXIT, err0[-3000:]
    assert time.monotonic() - t_kill < 60
    assert "another process of this run stopped or is unreachable" in err0 and "--resume" in err0
    assert [r["step"] for r in tr.metric_rows(wd)] == [1, 2]

    rc, out, err = tr.finish(tr.start_training(["--data-root", str(tiny_synthetic_root), "--workdir", str(wd),
                                                "--resume", "--local-processes", "2"], env))
    assert rc == 0, err[-3000:]
    assert "2 processes" in out and out.count("[train] done") == 1  # process 0 alone reports
    rows = tr.metric_rows(wd)
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3, 4]
    tr.assert_same_losses(rows, uninterrupted_run)  # the validation row included
    assert json.loads((wd / "config.json").read_text())["train"]["grouping"] == "sequential"
    assert (wd / "curves.png").is_file()


def test_two_process_evaluation_equals_one_process(tiny_synthetic_root, compile_cache, tmp_path):
    common = ["--data-root", str(tiny_synthetic_root), "--limit", "5", "--samples", "250", "--ransac-iterations",
              "2000", "--missing-gt-info", "rmse", "--no-progress"]
    out = {}
    for n, extra in ((1, []), (2, ["--local-processes", "2"])):
        path = tmp_path / f"eval{n}.json"
        p = subprocess.run([sys.executable, "-m", "experiments.eval_3dmatch", *common, "--json", str(path), *extra],
                           cwd=REPO, env=distributed.host_device_env(compile_cache, None), capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        out[n] = json.loads(path.read_text())
        assert p.stdout.count("RR (%)") == 1  # process 0 alone reports
        for key in ("timing", "timing_per_pair_s"):
            out[n].pop(key)
    assert out[1]["pairs"] == 5 and out[1] == out[2]


def test_mismatched_num_processes_is_named():
    port = distributed.free_port()
    base = [sys.executable, "-m", "experiments.distributed_check", "--coordinator", f"127.0.0.1:{port}",
            "--timeout", "20"]
    first = subprocess.Popen(base + ["--num-processes", "2", "--process-id", "0"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    second = subprocess.run(base + ["--num-processes", "3", "--process-id", "1"], capture_output=True, text=True,
                            timeout=120)
    first.kill()  # (it would stop by itself once its peer is declared gone; the kill test covers that)
    first.communicate(timeout=60)
    assert second.returncode == 2, second.stderr[-2000:]
    assert "--num-processes 3: the coordinator" in second.stderr and "runs 2 processes" in second.stderr


def test_bench_distributed_times_the_allreduce(tmp_path):
    out = tmp_path / "d.json"
    p = subprocess.run([sys.executable, "-m", "experiments.bench_distributed", "--no-train", "--params", "100000",
                        "--repeats", "2", "--json", str(out)], cwd=REPO, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    ar = json.loads(out.read_text())["allreduce"]
    assert ar["processes"] == 2 and ar["values"] == 100000 and 0 < ar["allreduce_s"] < 10
    assert "all-reduce of 100,000 float32" in p.stdout
