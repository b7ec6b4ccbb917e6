"""JAX's multi-process runtime for gmonet_jax: start-up with clear errors, and a local launcher.

* :func:`initialize` - ``jax.distributed.initialize`` from ``--coordinator HOST:PORT --num-processes N
  --process-id I`` (all three, or none: then a cluster JAX recognises by itself, e.g. SLURM, or a single
  process). On CPU it switches JAX's multi-process collectives on (the gloo implementation,
  ``jax_cpu_collectives_implementation``), which must happen before the runtime starts.
* :func:`launch_local` - ``--local-processes N``: run N copies of a command on this machine wired to a local
  coordinator; when one copy fails the others are stopped within ``grace_s`` seconds (no hang).

* Helpers the training and evaluation code uses so that the same code runs on one process or many:
  :func:`process_share` (which rows of a global batch this process builds), :func:`is_primary` (only process 0
  writes run files), :func:`gather_objects` (every process's JSON-able result, in process order),
  :func:`barrier`, and :func:`without_local_option` (the argv a launched copy gets).

``python -m experiments.distributed_check`` exercises the runtime end to end; ``tests/test_distributed.py`` runs
training and evaluation on two real processes.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence

import numpy as np

from gmonet_jax.errors import InputError

__all__ = ["initialize", "launch_local", "parse_coordinator", "free_port", "process_index", "process_count",
           "is_primary", "process_share", "gather_objects", "barrier", "without_local_option", "peer_lost",
           "exit_if_peer_lost", "PEER_LOST_EXIT", "stop_on_sigterm"]

_started = False  # jax.distributed.initialize ran in this process


def started() -> bool:
    """Whether this process joined a multi-process runtime (without touching JAX's backends)."""
    return _started


#: environment variables by which a cluster JAX detects by itself announces several processes
_CLUSTER_ENV = {"SLURM_NTASKS": "SLURM", "OMPI_COMM_WORLD_SIZE": "Open MPI", "JAX_COORDINATOR_ADDRESS": "JAX"}


def parse_coordinator(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); InputError naming ``--coordinator`` otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"--coordinator {text!r}: expected HOST:PORT (e.g. 10.0.0.1:29500)")
    return host, int(port)


def _cluster() -> str | None:
    for var, name in _CLUSTER_ENV.items():
        value = os.environ.get(var, "")
        if var == "JAX_COORDINATOR_ADDRESS" and value:
            return name
        if value.isdigit() and int(value) > 1:
            return name
    return None


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               *, timeout_s: int = 300, heartbeat_timeout_s: int = 100, shutdown_timeout_s: int = 10
               ) -> tuple[int, int]:
    """Start JAX's multi-process runtime; returns (process index, process count).

    Give all of ``coordinator`` / ``num_processes`` / ``process_id`` or none. None on a cluster JAX recognises
    (SLURM, Open MPI, ``JAX_COORDINATOR_ADDRESS``): ``jax.distributed.initialize()`` detects them; none
    elsewhere: a single process, nothing started. Errors name the option: a partial set, a process id outside
    [0, N), N < 1, a malformed address. A process that cannot reach the coordinator within ``timeout_s`` fails;
    one that stops answering is declared dead by the others after ``heartbeat_timeout_s``; a process that exits
    waits at most ``shutdown_timeout_s`` for the others at the shutdown barrier.
    """
    import jax

    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    if any(v is not None for v in given.values()) and any(v is None for v in given.values()):
        missing = ", ".join(k for k, v in given.items() if v is None)
        raise InputError(f"multi-process start-up needs --coordinator, --num-processes and --process-id together; "
                         f"missing {missing}")
    if coordinator is None:
        cluster = _cluster()
        if cluster is None:
            return 0, 1
        _cpu_collectives(jax)
        jax.distributed.initialize(initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_timeout_s,
                                   shutdown_timeout_seconds=shutdown_timeout_s)
        _mark_started()
        return jax.process_index(), jax.process_count()
    parse_coordinator(coordinator)
    if int(num_processes) < 1:
        raise InputError(f"--num-processes {num_processes}: must be >= 1")
    if not 0 <= int(process_id) < int(num_processes):
        raise InputError(f"--process-id {process_id}: must be in [0, --num-processes = {num_processes})")
    _cpu_collectives(jax)
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=int(num_processes),
                               process_id=int(process_id), initialization_timeout=timeout_s,
                               heartbeat_timeout_seconds=heartbeat_timeout_s,
                               shutdown_timeout_seconds=shutdown_timeout_s)
    _mark_started()
    if jax.process_count() != int(num_processes):  # the coordinator's count wins; a disagreement is a user error
        raise InputError(f"--num-processes {num_processes}: the coordinator at {coordinator} runs "
                         f"{jax.process_count()} processes; give every process the same --num-processes")
    return jax.process_index(), jax.process_count()


def _mark_started() -> None:
    global _started
    _started = True


def _cpu_collectives(jax) -> None:
    """Cross-process collectives on CPU need an implementation chosen before the backend starts (gloo ships with
    jaxlib); accelerators bring their own."""
    if os.environ.get("JAX_PLATFORMS", "cpu").split(",")[0] in ("", "cpu"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")


def free_port() -> int:
    """A TCP port that is free on this machine now (for a local coordinator)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def host_device_env(env: dict | None = None, devices: int | None = None) -> dict:
    """A copy of ``env`` (default ``os.environ``) whose ``XLA_FLAGS`` force ``devices`` CPU devices per process,
    or none when ``devices`` is None (a forced count already there is dropped either way)."""
    out = dict(os.environ if env is None else env)
    flags = [f for f in out.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f]
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    out["XLA_FLAGS"] = " ".join(flags)
    return out


def launch_local(num: int, module: str, argv: Sequence[str], *, grace_s: float = 20.0, env: dict | None = None,
                 log=print, **popen) -> int:
    """Run ``python -m module argv --coordinator 127.0.0.1:PORT --num-processes num --process-id i`` for i < num
    and wait. Returns 0 when all succeed, else the first failing copy's exit status; after a failure the other
    copies get SIGTERM, and SIGKILL ``grace_s`` seconds later, so nothing waits forever on a dead peer.
    Each copy sees one CPU device (a forced host device count in ``XLA_FLAGS`` is dropped). ``popen``: passed to
    ``subprocess.Popen`` (``cwd``, ``stdout``, ``stderr``)."""
    if num < 1:
        raise InputError(f"--local-processes {num}: must be >= 1")
    port = free_port()
    child_env = host_device_env(env)
    procs = []
    for i in range(num):
        cmd = [sys.executable, "-m", module, *argv, "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(num),
               "--process-id", str(i)]
        procs.append(subprocess.Popen(cmd, env=child_env, **popen))
    log(f"[distributed] started {num} local processes of {module}, coordinator 127.0.0.1:{port}")
    failed = None
    while any(p.poll() is None for p in procs):
        for i, p in enumerate(procs):
            if p.poll() not in (None, 0) and failed is None:
                failed = (i, p.returncode)
                how = (f"was killed by signal {-p.returncode}" if p.returncode < 0 else
                       f"exited with status {p.returncode}")
                log(f"[distributed] process {i} {how}; stopping the others")
                _stop_all(procs, grace_s)
        time.sleep(0.1)
    if failed is None:
        bad = [(i, p.returncode) for i, p in enumerate(procs) if p.returncode != 0]
        failed = bad[0] if bad else None
    if failed is None:
        return 0
    code = int(failed[1])
    return code if code > 0 else PEER_LOST_EXIT  # a copy killed by a signal is a lost peer (documented: 3)


def _stop_all(procs, grace_s: float) -> None:
    """After one copy failed: let the others notice and exit by themselves (they stop within seconds when a peer
    is lost), then SIGTERM (which :func:`stop_on_sigterm` turns into a clean exit), then SIGKILL."""
    for signal_them in (None, "terminate", "kill"):
        if signal_them is not None:
            for q in procs:
                if q.poll() is None:
                    getattr(q, signal_them)()
        deadline = time.monotonic() + (grace_s if signal_them != "kill" else 5.0)
        while any(q.poll() is None for q in procs) and time.monotonic() < deadline:
            time.sleep(0.1)


def stop_on_sigterm() -> None:
    """SIGTERM (how the local launcher stops the surviving copies) raises ``SystemExit(PEER_LOST_EXIT)`` in the
    main thread, so ``finally`` blocks and context managers run: the data loader's workers stop and free their
    shared memory instead of leaving it to the resource tracker, which reports each block as leaked."""

    def handler(_signum, _frame):
        raise SystemExit(PEER_LOST_EXIT)

    signal.signal(signal.SIGTERM, handler)


def without_local_option(argv: Sequence[str]) -> list[str]:
    """``argv`` without ``--local-processes N`` (what each launched copy is given)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--local-processes":
            skip = True
        elif not a.startswith("--local-processes="):
            out.append(a)
    return out


# ----------------------------------------------------------------------------------------------------------
# What the training and evaluation code asks of the runtime (one process: trivial answers, no communication)


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_primary() -> bool:
    """True on process 0, the only one that writes run files (metrics, curves, config, eval results)."""
    return process_index() == 0


def process_share(batch_size: int, index: int | None = None, count: int | None = None) -> tuple[int, int]:
    """Rows [start, stop) of a global batch of ``batch_size`` pairs that process ``index`` of ``count`` builds
    (contiguous blocks in process order, as ``jax.make_array_from_process_local_data`` assembles them)."""
    index = process_index() if index is None else index
    count = process_count() if count is None else count
    if batch_size % count:
        raise InputError(f"train.batch_size={batch_size} must be a multiple of the number of processes ({count}): "
                         "every process builds an equal share of each global batch")
    share = batch_size // count
    return index * share, (index + 1) * share


def barrier(name: str) -> None:
    """Wait until every process has reached this point (no-op for one process)."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def gather_objects(obj) -> list:
    """Every process's ``obj`` (JSON-able), in process order; ``[obj]`` for one process. Floats round-trip
    exactly (JSON writes the shortest repr), NaN included."""
    if process_count() == 1:
        return [obj]
    from jax.experimental import multihost_utils

    data = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([data.size], np.int64))).reshape(-1)
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[:data.size] = data
    rows = np.asarray(multihost_utils.process_allgather(padded)).reshape(len(sizes), -1)
    return [json.loads(bytes(row[:n]).decode()) for row, n in zip(rows, sizes, strict=True)]


#: exit status of a process that stops because another process of its run died
PEER_LOST_EXIT = 3
_PEER_LOST_SIGNS = ("gloo", "connection closed", "connection reset", "coordination service", "deadline_exceeded",
                    "unavailable:", "heartbeat", "barrier timed out", "broken pipe")


def peer_lost(error: BaseException) -> bool:
    """Whether ``error`` is a collective or coordination failure of a multi-process run (a peer died or is
    unreachable), as opposed to a bug or bad input."""
    text = f"{type(error).__name__}: {error}".lower()
    return started() and process_count() > 1 and any(sign in text for sign in _PEER_LOST_SIGNS)


_BEFORE_ABRUPT_EXIT: list = []


def before_abrupt_exit(fn) -> None:
    """Run ``fn()`` before :func:`exit_if_peer_lost` / :func:`exit_now` leave with ``os._exit`` (which skips
    ``finally`` blocks): the data loaders register their ``close``, so their workers' shared memory is freed
    rather than reported as leaked by the resource tracker. Idempotent per ``fn``."""
    if fn not in _BEFORE_ABRUPT_EXIT:
        _BEFORE_ABRUPT_EXIT.append(fn)


def _run_before_abrupt_exit() -> None:
    while _BEFORE_ABRUPT_EXIT:
        try:
            _BEFORE_ABRUPT_EXIT.pop()()
        except Exception:  # noqa: BLE001, S110 - leaving anyway; a failed clean-up must not block the exit
            pass


def exit_if_peer_lost(error: BaseException, prog: str = "gmonet_jax") -> None:
    """When ``error`` means another process died: one line on stderr and exit :data:`PEER_LOST_EXIT` now -
    without the runtime's shutdown barrier, which would wait for the dead process and then abort. Checkpoints
    already written stay intact (they are committed atomically), so the run resumes with ``--resume``."""
    if not peer_lost(error):
        return
    first = (str(error).strip().splitlines() or [type(error).__name__])[0][:300]
    print(f"{prog}: error: process {process_index()} of {process_count()}: another process of this run stopped or "
          f"is unreachable ({first}). Stopping; restart every process with --resume to continue from the last "
          "checkpoint.", file=sys.stderr, flush=True)
    sys.stdout.flush()
    _run_before_abrupt_exit()
    os._exit(PEER_LOST_EXIT)


def exit_now(code: int) -> None:
    """In a multi-process run, exit with ``code`` at once, skipping the runtime's shutdown barrier (which waits
    for every other process, then aborts when one is busy or gone); elsewhere, return."""
    if started():
        sys.stdout.flush()
        sys.stderr.flush()
        _run_before_abrupt_exit()
        os._exit(code)
