"""Benchmark multi-process training on this machine: throughput of 1 process x D devices against D processes x
1 device, and the cost of the gradient all-reduce across processes.

    python -m experiments.bench_distributed                      # cpu_demo on the synthetic data, 2 devices
    python -m experiments.bench_distributed --steps 8 --json docs/bench/distributed.json
    python -m experiments.bench_distributed --no-train           # the all-reduce alone (seconds)

Training: the real command (``experiments.train_3dmatch``) runs twice with the same preset, seed and global batch
(``train.batch_size = D``, ``train.grouping = sequential``): once as one process with D forced host devices, once
with ``--local-processes D``. Throughput = global batch / median step time over the steps after the first (which
compiles). All-reduce: D local processes sum a float32 vector of the model's parameter count across processes
(one jitted reduction over a global array, as the gradient all-reduce of the step) and report the median time;
the communication share of a step is that time over the multi-process step time. Prints a table; ``--json``
writes every number.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.common import add_verbose_arg, command, lazy, nonneg_int, positive_int

distributed = lazy("gmonet_jax.distributed")
jax, jnp, np = lazy("jax"), lazy("jax.numpy"), lazy("numpy")
sharding = lazy("jax.sharding")


REPO = Path(__file__).resolve().parents[1]
#: parameters of the 3dmatch / cpu_demo model (bench_model), the size of the gradient all-reduce
DEFAULT_PARAMS = 9_447_202


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_distributed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu_demo", help="training preset (default cpu_demo)")
    p.add_argument("--data-root", type=Path, default=None,
                   help="3DMatch-layout root to train on (default: the synthetic dataset of the main command)")
    p.add_argument("--devices", type=positive_int, default=2, help="D: devices / processes (default 2)")
    p.add_argument("--steps", type=positive_int, default=6, help="training steps per run (default 6; >= 3)")
    p.add_argument("--params", type=positive_int, default=DEFAULT_PARAMS,
                   help=f"all-reduce size in float32 values (default {DEFAULT_PARAMS:,}, the model's parameters)")
    p.add_argument("--repeats", type=positive_int, default=5, help="all-reduce repeats (default 5)")
    p.add_argument("--no-train", action="store_true", help="measure the all-reduce only")
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--allreduce-worker", type=nonneg_int, default=None, help=argparse.SUPPRESS)  # internal
    p.add_argument("--coordinator", help=argparse.SUPPRESS)
    p.add_argument("--num-processes", type=positive_int, help=argparse.SUPPRESS)
    p.add_argument("--process-id", type=nonneg_int, help=argparse.SUPPRESS)
    add_verbose_arg(p)
    return p


def allreduce_worker(args) -> None:
    """One of the D processes: time a cross-process sum of a ``--params`` float32 vector."""
    distributed.initialize(args.coordinator, args.num_processes, args.process_id, timeout_s=60)
    mesh = sharding.Mesh(np.array(jax.devices()), ("p",))
    local = np.full((jax.local_device_count(), args.params), 1.0 + distributed.process_index(), np.float32)
    glob = jax.make_array_from_process_local_data(sharding.NamedSharding(mesh, sharding.PartitionSpec("p")), local)
    reduce = jax.jit(lambda x: jnp.sum(x, axis=0), out_shardings=sharding.NamedSharding(mesh, sharding.PartitionSpec()))
    jax.block_until_ready(reduce(glob))  # compile
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(reduce(glob))
        times.append(time.perf_counter() - t0)
    if distributed.is_primary():
        print(json.dumps({"allreduce_s": float(np.median(times)), "allreduce_times_s": times,
                          "values": args.params, "mbytes": args.params * 4 / 1e6,
                          "processes": distributed.process_count()}), flush=True)


def measure_allreduce(devices: int, params: int, repeats: int) -> dict:
    """Run :func:`allreduce_worker` on ``devices`` local processes; process 0's numbers."""
    with tempfile.TemporaryFile("w+") as fh:
        code = launch_with_stdout(devices, ["--allreduce-worker", "0", "--params", str(params),
                                            "--repeats", str(repeats)], fh)
        fh.seek(0)
        rows = [json.loads(line) for line in fh.read().splitlines() if line.startswith("{")]
    if code or not rows:
        raise SystemExit(f"the all-reduce processes failed (exit {code})")
    return rows[0]


def launch_with_stdout(devices: int, argv: list[str], fh) -> int:
    """:func:`gmonet_jax.distributed.launch_local` of this module with the copies' stdout in ``fh``."""
    return distributed.launch_local(devices, "experiments.bench_distributed", argv, log=lambda *_: None, cwd=REPO,
                                    stdout=fh, stderr=subprocess.DEVNULL)


def _env(devices: int | None) -> dict:
    return distributed.host_device_env(devices=devices)


def train_run(args, workdir: Path, processes: int) -> dict:
    """One training run (1 process x D devices, or D processes x 1 device); step times from its metrics."""
    cmd = [sys.executable, "-m", "experiments.train_3dmatch", "--preset", args.preset, "--workdir", str(workdir),
           "--max-steps", str(args.steps), "--no-eval", "--no-progress", "--val-rr-pairs", "0",
           "--set", f"train.batch_size={args.devices}", "--set", "train.grouping=sequential"]
    if args.data_root is not None:
        cmd += ["--data-root", str(args.data_root)]
    if processes > 1:
        cmd += ["--local-processes", str(processes)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, env=_env(None if processes > 1 else args.devices), capture_output=True,
                       text=True, timeout=3600)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(f"training with {processes} process(es) failed (exit {p.returncode}):\n{p.stderr[-2000:]}")
    rows = [json.loads(r) for r in (workdir / "metrics.jsonl").read_text().splitlines() if r.strip()]
    train = [r for r in rows if r["kind"] == "train"]
    step_s = np.diff([0.0] + [r["time"] for r in train])[1:]  # without the first (compiling) step
    med = float(np.median(step_s))
    return {"processes": processes, "devices_per_process": 1 if processes > 1 else args.devices,
            "steps": len(train), "first_step_s": float(train[0]["time"]), "step_s": med,
            "step_times_s": [float(x) for x in step_s], "pairs_per_s": args.devices / med, "wall_s": wall,
            "losses": [r["loss"] for r in train]}


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.allreduce_worker is not None:
        allreduce_worker(args)
        return 0
    if args.steps < 3:
        raise SystemExit("--steps must be >= 3 (the first step compiles)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
    result = {"machine": f"{os.cpu_count()} CPU cores", "device": jax.devices()[0].device_kind,
              "date": time.strftime("%Y-%m-%d"), "preset": args.preset, "devices": args.devices}
    result["allreduce"] = measure_allreduce(args.devices, args.params, args.repeats)
    ar = result["allreduce"]
    print(f"all-reduce of {ar['values']:,} float32 ({ar['mbytes']:.1f} MB) over {args.devices} processes: "
          f"{1e3 * ar['allreduce_s']:.1f} ms (median of {args.repeats})")
    if not args.no_train:
        with tempfile.TemporaryDirectory() as tmp:
            one = train_run(args, Path(tmp) / "one", 1)
            many = train_run(args, Path(tmp) / "many", args.devices)
        result.update(one_process=one, multi_process=many,
                      communication_share=ar["allreduce_s"] / many["step_s"],
                      max_loss_rel_diff=float(max(abs(a - b) / max(abs(a), 1e-12)
                                                  for a, b in zip(one["losses"], many["losses"], strict=True))))
        print(f"{'layout':<28}{'step (s)':>10}{'pairs/s':>10}{'first step (s)':>16}")
        for name, r in ((f"1 process x {args.devices} devices", one),
                        (f"{args.devices} processes x 1 device", many)):
            print(f"{name:<28}{r['step_s']:>10.2f}{r['pairs_per_s']:>10.3f}{r['first_step_s']:>16.1f}")
        print(f"communication share of a multi-process step: {100 * result['communication_share']:.1f} %; "
              f"largest relative loss difference between the runs: {result['max_loss_rel_diff']:.1e}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
