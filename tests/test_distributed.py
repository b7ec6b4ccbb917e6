"""gmonet_jax.distributed and experiments.distributed_check: two real local processes on JAX's multi-process
runtime (gloo collectives on CPU), a failing process that must not leave the other hanging, and clear errors."""

import subprocess
import sys
import time

import pytest

from experiments import distributed_check
from gmonet_jax import distributed
from gmonet_jax.errors import InputError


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
