"""Check JAX's multi-process runtime on this machine or cluster: start-up, a global array from per-process
shares, a collective reduction.

    python -m experiments.distributed_check --local-processes 2                  # 2 processes on this machine
    python -m experiments.distributed_check --coordinator HOST:PORT --num-processes N --process-id I
    srun -n 4 python -m experiments.distributed_check                             # SLURM: detected by JAX

Every process contributes its own rows (process i: rows of value i + 1) to one global array sharded over all
devices of all processes (``jax.make_array_from_process_local_data``); a jitted sum over it must equal
sum_i (i + 1) x rows. Process 0 prints the result; exit 0 when every process agrees. On CPU the collectives
run on gloo (``gmonet_jax.distributed``). ``--fail-process I`` makes process I exit with status 1 before the
reduction (the fault test): the others must stop too, not wait forever. ``--checkpoint DIR`` also saves that array
with every process taking part, into the periodic and the best checkpoint at the same step (as the end of a
training epoch does; DIR must be one folder that every process sees, e.g. on a shared file system), restores it
and checks the sum again.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.common import (
    add_distributed_args,
    add_verbose_arg,
    command,
    lazy,
    nonneg_int,
    positive_int,
    start_distributed,
)

checkpoints, distributed = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.distributed")
jax, jnp, np = lazy("jax"), lazy("jax.numpy"), lazy("numpy")
sharding = lazy("jax.sharding")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.distributed_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_distributed_args(p)
    p.add_argument("--rows", type=positive_int, default=4, help="rows each process contributes (default 4)")
    p.add_argument("--fail-process", type=nonneg_int, default=None, help="this process exits 1 (fault test)")
    p.add_argument("--checkpoint", type=Path, default=None, metavar="DIR",
                   help="also write, restore and check an orbax checkpoint of the array in DIR/checkpoints (a "
                        "folder every process sees)")
    p.add_argument("--timeout", type=positive_int, default=60,
                   help="seconds to wait for the other processes at start-up (default 60)")
    add_verbose_arg(p)
    return p


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    code = start_distributed(args, "experiments.distributed_check", argv, timeout_s=args.timeout)
    if code is not None:
        if code:
            raise SystemExit(code)
        return 0
    index, count = distributed.process_index(), distributed.process_count()
    if args.fail_process is not None and args.fail_process == index:
        print(f"process {index}: failing on purpose (--fail-process)", file=sys.stderr, flush=True)
        raise SystemExit(1)
    mesh = sharding.Mesh(np.array(jax.devices()), ("data",))
    local_devices = jax.local_device_count()
    rows = args.rows * local_devices  # divisible over this process's devices
    local = np.full((rows, 3), float(index + 1), np.float32)
    # a collective with a dead peer raises; the command wrapper says so in one line and exits 3
    glob = jax.make_array_from_process_local_data(sharding.NamedSharding(mesh, sharding.PartitionSpec("data")), local)
    total = float(jax.jit(jnp.sum)(glob))
    expected = float(sum((i + 1) * rows * 3 for i in range(count)))
    ok = abs(total - expected) < 1e-3 * expected
    if index == 0:
        print(f"{count} processes, {jax.device_count()} devices ({jax.devices()[0].platform}), global array "
              f"{glob.shape}: sum {total:g}, expected {expected:g} -> {'ok' if ok else 'WRONG'}", flush=True)
    if not ok:
        raise SystemExit(1)
    if args.checkpoint is not None:
        ckpt = checkpoints.Checkpointer(args.checkpoint)
        state = {"x": glob}
        ckpt.save(1, state, {"check": "distributed"})  # the same step into both managers, as an epoch's end
        ckpt.save_best(1, state, {"check": "distributed"}, score=total)
        ckpt.wait()
        back, _ = ckpt.restore_latest(state)
        ckpt.close()
        again = float(jax.jit(jnp.sum)(back["x"]))
        if index == 0:
            print(f"checkpoint in {ckpt.root}: written by {count} processes, restored sum {again:g} -> "
                  f"{'ok' if again == total else 'WRONG'}", flush=True)
        if again != total:
            raise SystemExit(1)
    return 0


if __name__ == "__main__":
    main()
