"""Benchmark the full training step (network + PGMO + mini-batch FGMO + losses + Adam) on a real pair.

    python -m experiments.bench_train [--preset 3dmatch] [--pair PATH.npz] [--repeats 3] [--json PATH]

Times one jitted ``train_step`` with both optimizers and without them (``loss.use_pgm = use_mbm = False``), so
the difference is the share of the step spent in PGMO/FGMO (paper, on a TITAN GPU: PGMO 150 ms, FGMO 90 ms).
Prints a table; ``--json`` writes compile_s / step_s per variant, solver_share and peak_rss_gb.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from experiments.common import add_pair_arg, add_verbose_arg, command, lazy, pair_file, positive_int
from gmonet_jax.config import get_config

training = lazy("gmonet_jax.train")
loader, sources = lazy("gmonet_jax.data.loader"), lazy("gmonet_jax.data.sources")
jax, np = lazy("jax"), lazy("numpy")


def time_variant(cfg, batch, repeats: int) -> dict[str, float]:
    bb = loader.stack_batches([batch])
    tx = training.make_optimizer(cfg.train, 1000)
    state = training.init_state(cfg, batch, tx)
    mesh = training.data_mesh(1)
    state = training.replicate(state, mesh)
    dev_batch = training.shard_batch(bb, mesh)
    t0, c0 = time.perf_counter(), time.process_time()
    compiled = training.train_step.lower(state, dev_batch, cfg, 1000).compile()
    compile_s, compile_cpu = time.perf_counter() - t0, time.process_time() - c0
    times, cpus = [], []
    for _ in range(repeats + 1):  # the first run warms up buffers
        t0, c0 = time.perf_counter(), time.process_time()
        state, (m, extra) = compiled(state, dev_batch)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return {"compile_s": compile_s, "compile_cpu_s": compile_cpu, "step_s": float(np.median(times[1:])),
            "step_cpu_s": float(np.median(cpus[1:])), "loss": float(np.asarray(m.loss)[0])}


@command
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="3dmatch", help="config preset (default 3dmatch)")
    add_pair_arg(p)
    p.add_argument("--repeats", type=positive_int, default=3, help="timed steps per variant (median; default 3)")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    p.add_argument("--per-solver", action="store_true",
                   help="also time the step without PGMO and without FGMO alone (two more compiles): pgmo_s and "
                        "fgmo_s = full step minus the step without that solver (forward + backward)")
    add_verbose_arg(p)
    args = p.parse_args(argv)
    pair = pair_file(args.pair)
    cfg = get_config(args.preset)
    source = sources.NpzPairSource([pair])
    ladder = loader.calibrate_budget_ladder(source, cfg.data, training=False, num_classes=1, margin=1.0)
    batch = loader.make_batch(source[0], cfg.data, training=False, ladder=ladder)
    lengths = batch.lengths
    results = {"preset": cfg.name, "pair": pair.name, "points_per_level_ref": lengths[0].tolist(),
               "budget": list(batch.budget()), "devices": str(jax.devices()[0].device_kind), "variants": {}}
    variants = [("full", cfg), ("no_solvers", cfg.replace(loss=cfg.loss.replace(use_pgm=False, use_mbm=False)))]
    if args.per_solver:
        variants += [("no_pgmo", cfg.replace(loss=cfg.loss.replace(use_pgm=False))),
                     ("no_fgmo", cfg.replace(loss=cfg.loss.replace(use_mbm=False)))]
    for name, c in variants:
        results["variants"][name] = time_variant(c, batch, args.repeats)
    v = results["variants"]
    full, base = v["full"], v["no_solvers"]
    results["solver_share"] = max(0.0, (full["step_s"] - base["step_s"]) / full["step_s"])
    if args.per_solver:
        results["pgmo_s"] = max(0.0, full["step_s"] - v["no_pgmo"]["step_s"])
        results["fgmo_s"] = max(0.0, full["step_s"] - v["no_fgmo"]["step_s"])
    results["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(f"train step on {pair.name} ({cfg.name} preset), ref points per level {lengths[0].tolist()}, "
          f"budget {list(batch.budget())}")
    print(f"{'variant':<12}{'compile s':>11}{'step s':>9}{'step CPU s':>12}{'loss':>9}")
    for name, r in results["variants"].items():
        print(f"{name:<12}{r['compile_s']:>11.1f}{r['step_s']:>9.2f}{r['step_cpu_s']:>12.2f}{r['loss']:>9.3f}")
    print(f"share of the step in PGMO + FGMO: {100 * results['solver_share']:.1f}%   "
          f"peak RSS {results['peak_rss_gb']:.2f} GB")
    if args.per_solver:
        print(f"PGMO {1000 * results['pgmo_s']:.0f} ms, FGMO {1000 * results['fgmo_s']:.0f} ms per step "
              "(forward + backward; paper Table IV, TITAN RTX: PGMO 150 ms, FGMO 90 ms)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
