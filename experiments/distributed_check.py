"""Check JAX's multi-process runtime on this machine or cluster: start-up, a global array from per-process
shares, a collective reduction.

    python -m experiments.distributed_check --local-processes 2                  # 2 processes on this machine
    python -m experiments.distributed_check --coordinator HOST:PORT --num-processes N --process-id I
    srun -n 4 python -m experiments.distributed_check                             # SLURM: detected by JAX

Every process contributes its own rows (process i: rows of value i + 1) to one global array sharded over all
devices of all processes (``jax.make_array_from_process_local_data``); a jitted sum over it must equal
sum_i (i + 1) x rows. Process 0 prints the result; exit 0 when every process agrees. On CPU the collectives
run on gloo (``gmonet_jax.distributed``). ``--fail-process I`` makes process I exit with status 1 before the
reduction (the fault test): the others must stop too, not wait forever.
"""

from __future__ import annotations

import argparse
import sys

from experiments.common import add_verbose_arg, command, nonneg_int, positive_int


def add_distributed_args(p: argparse.ArgumentParser) -> None:
    """The multi-process options (all three of --coordinator / --num-processes / --process-id, or none)."""
    g = p.add_argument_group("several processes (JAX's multi-process runtime)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0's coordinator")
    g.add_argument("--num-processes", type=positive_int, help="number of processes in the run")
    g.add_argument("--process-id", type=nonneg_int, help="this process's index, 0 .. N-1")
    g.add_argument("--local-processes", type=positive_int, metavar="N",
                   help="start N copies of this command on this machine, wired to a local coordinator")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.distributed_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_distributed_args(p)
    p.add_argument("--rows", type=positive_int, default=4, help="rows each process contributes (default 4)")
    p.add_argument("--fail-process", type=nonneg_int, default=None, help="this process exits 1 (fault test)")
    p.add_argument("--timeout", type=positive_int, default=60,
                   help="seconds to wait for the other processes at start-up (default 60)")
    add_verbose_arg(p)
    return p


def _without_local(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--local-processes":
            skip = True
            continue
        if a.startswith("--local-processes="):
            continue
        out.append(a)
    return out


@command
def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from gmonet_jax import distributed

    if args.local_processes is not None:
        if args.coordinator is not None:
            raise SystemExit("--local-processes starts its own coordinator; drop --coordinator")
        code = distributed.launch_local(args.local_processes, "experiments.distributed_check", _without_local(argv))
        if code:
            raise SystemExit(code)
        return 0
    index, count = distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                                          timeout_s=args.timeout)
    if args.fail_process is not None and args.fail_process == index:
        print(f"process {index}: failing on purpose (--fail-process)", file=sys.stderr, flush=True)
        raise SystemExit(1)
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()), ("data",))
    local_devices = jax.local_device_count()
    rows = args.rows * local_devices  # divisible over this process's devices
    local = np.full((rows, 3), float(index + 1), np.float32)
    try:
        glob = jax.make_array_from_process_local_data(NamedSharding(mesh, P("data")), local)
        total = float(jax.jit(jnp.sum)(glob))
    except Exception as e:  # noqa: BLE001 - a collective with a dead peer: say so in one line
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise SystemExit(f"process {index}: the collective failed - another process stopped or is unreachable "
                         f"({first})") from None
    expected = float(sum((i + 1) * rows * 3 for i in range(count)))
    ok = abs(total - expected) < 1e-3 * expected
    if index == 0:
        print(f"{count} processes, {jax.device_count()} devices ({jax.devices()[0].platform}), global array "
              f"{glob.shape}: sum {total:g}, expected {expected:g} -> {'ok' if ok else 'WRONG'}", flush=True)
    if not ok:
        raise SystemExit(1)
    return 0


if __name__ == "__main__":
    main()
