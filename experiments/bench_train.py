"""Benchmark the full training step (network + PGMO + mini-batch FGMO + losses + Adam) on a real pair.

    python -m experiments.bench_train [--preset 3dmatch] [--pair PATH.npz] [--repeats 3] [--json PATH]
        [--stages] [--profile DIR] [--per-solver | --ablation]

Times one jitted ``train_step`` with both optimizers and without them (``loss.use_pgm = use_mbm = False``), so
the difference is the share of the step spent in PGMO/FGMO (paper, on a TITAN GPU: PGMO 150 ms, FGMO 90 ms).
The step is timed at ``--at-step`` (default: past every loss term's warm-up and ramp, so the solvers run).
``--stages``: a per-stage table - the host's batch building, then each stage of the step compiled alone
(gmonet_jax.train.profile: encoder, transformer, heads + decoder, the losses, PGMO, FGMO, the optimizer) with
its forward and its backward (forward + VJP minus forward). ``--profile DIR``: a ``jax.profiler`` trace of two
full steps in DIR (open it with TensorBoard's profile plugin or xprof). Prints tables; ``--json`` writes
compile_s / step_s / temp_gb (the compiled step's temporary buffers) per variant, solver_share, the stages
(with each differentiable stage's forward + VJP temp_gb) and peak_rss_gb. ``--ablation``: the four variants of
``experiments.ablation`` instead, with exactly its loss switches (the fine circle loss where L_mbm is off), so
each variant's training cost per step sits beside its registration recall.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from experiments.common import (
    add_pair_arg,
    add_verbose_arg,
    command,
    lazy,
    median_times,
    nonneg_int,
    pair_file,
    positive_int,
)
from gmonet_jax.config import get_config

training, profile = lazy("gmonet_jax.train"), lazy("gmonet_jax.train.profile")
train_loop = lazy("gmonet_jax.train.loop")
loader, sources = lazy("gmonet_jax.data.loader"), lazy("gmonet_jax.data.sources")
jax, np = lazy("jax"), lazy("numpy")


def solvers_running_step(cfg) -> int:
    """The first step at which every scheduled loss term has its plateau weight (0 when none is scheduled)."""
    lc = cfg.loss
    return max(lc.pgm_warmup_steps + lc.pgm_ramp_steps, lc.mbm_warmup_steps + lc.mbm_ramp_steps)


def prepared_step(cfg, batch, at_step: int):
    """(compiled train step, its state placed at ``at_step``, the device batch, compile wall s, compile CPU s)."""
    bb = loader.stack_batches([batch])
    steps_per_epoch = max(1000, at_step + 10)
    tx = training.make_optimizer(cfg.train, steps_per_epoch)
    state = training.at_step(training.init_state(cfg, batch, tx), at_step)
    mesh = training.data_mesh(1)
    state = training.replicate(state, mesh)
    dev_batch = training.shard_batch(bb, mesh)
    t0, c0 = time.perf_counter(), time.process_time()
    compiled = training.train_step.lower(state, dev_batch, cfg, steps_per_epoch).compile()
    train_loop.release_host_memory()  # as the training loop does after a compile
    return compiled, state, dev_batch, time.perf_counter() - t0, time.process_time() - c0


def temp_gb(compiled) -> float:
    """The compiled step's temporary buffers (XLA's memory analysis, GB): what one step adds to the resident
    memory of the parameters, the optimizer state and the runtime."""
    mem = compiled.memory_analysis()
    return float(getattr(mem, "temp_size_in_bytes", 0) or 0) / 1e9 if mem is not None else float("nan")


def variant_configs(cfg, per_solver: bool = False, ablation: bool = False) -> list[tuple[str, object]]:
    """(name, config) of each timed variant: the full step and the step without the solvers; with ``per_solver``
    also without each solver alone; with ``ablation`` the ablation's four variants instead (its switches)."""
    if ablation:
        from experiments.ablation import VARIANTS, variant_switches

        return [(name, cfg.replace(loss=cfg.loss.replace(**variant_switches(name)))) for name in VARIANTS]
    variants = [("full", cfg), ("no_solvers", cfg.replace(loss=cfg.loss.replace(use_pgm=False, use_mbm=False)))]
    if per_solver:
        variants += [("no_pgmo", cfg.replace(loss=cfg.loss.replace(use_pgm=False))),
                     ("no_fgmo", cfg.replace(loss=cfg.loss.replace(use_mbm=False)))]
    return variants


def time_variant(cfg, batch, repeats: int, at_step: int) -> tuple[dict[str, float], tuple]:
    """(timings, (compiled step, its state after the timed steps, device batch) for a trace)."""
    compiled, state, dev_batch, compile_s, compile_cpu = prepared_step(cfg, batch, at_step)
    times, cpus = [], []
    for _ in range(repeats + 1):  # the first run warms up buffers
        t0, c0 = time.perf_counter(), time.process_time()
        state, (m, extra) = compiled(state, dev_batch)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return ({"compile_s": compile_s, "compile_cpu_s": compile_cpu, "step_s": float(np.median(times[1:])),
             "step_cpu_s": float(np.median(cpus[1:])), "loss": float(np.asarray(m.loss)[0]),
             "temp_gb": temp_gb(compiled)},
            (compiled, state, dev_batch))


def time_stages(cfg, source, ladder, repeats: int) -> list[dict]:
    """Rows (stage, forward_s, backward_s, compile_s) of the host's batch building and each stage of the step."""
    sample = source[0]
    host = median_times(lambda: loader.make_batch(sample, cfg.data, training=True, ladder=ladder), repeats,
                        block=False)
    rows = [{"stage": "host: batch building (make_batch, training)", "forward_s": host[0], "backward_s": None,
             "compile_s": 0.0}]
    batch = jax.tree.map(jax.numpy.asarray, loader.make_batch(sample, cfg.data, training=True, ladder=ladder))
    tx = training.make_optimizer(cfg.train, 1000)
    params = training.init_state(cfg, batch, tx).params
    for stage in profile.train_stages(cfg, params, batch, jax.random.key(0), tx=tx):
        t0 = time.perf_counter()
        fwd = stage.forward()
        jax.block_until_ready(fwd())  # compiles
        row = {"stage": stage.name, "compile_s": time.perf_counter() - t0,
               "forward_s": median_times(fwd, repeats, warm_up=False)[0], "backward_s": None}
        if stage.differentiable:
            t0 = time.perf_counter()
            both = stage.forward_backward()
            jax.block_until_ready(both())
            row["compile_s"] += time.perf_counter() - t0
            row["backward_s"] = max(0.0, median_times(both, repeats, warm_up=False)[0] - row["forward_s"])
            row["temp_gb"] = stage.backward_temp_bytes() / 1e9
        rows.append(row)
    return rows


def print_stages(rows: list[dict], step_s: float) -> None:
    total = sum(r["forward_s"] + (r["backward_s"] or 0.0) for r in rows[1:])
    print(f"\n{'stage (one pair, compiled alone)':<46}{'forward ms':>11}{'backward ms':>12}{'share':>8}"
          f"{'fwd+bwd temp GB':>17}")
    for r in rows:
        own = r["forward_s"] + (r["backward_s"] or 0.0)
        back = "-" if r["backward_s"] is None else f"{1000 * r['backward_s']:.0f}"
        share = f"{100 * own / total:.1f}%" if r is not rows[0] else "(host)"
        temp = f"{r['temp_gb']:.3f}" if "temp_gb" in r else "-"
        print(f"{r['stage']:<46}{1000 * r['forward_s']:>11.0f}{back:>12}{share:>8}{temp:>17}")
    print(f"{'sum of the device stages':<46}{1000 * total:>11.0f}{'':>12}{'':>8}   whole step {1000 * step_s:.0f} ms")


def write_trace(step, folder: Path) -> None:
    """A jax.profiler trace of two full steps in ``folder``; ``step``: (compiled step, state, device batch) of a
    :func:`time_variant` (already run, so nothing compiles or warms up inside the trace)."""
    compiled, state, dev_batch = step
    folder.mkdir(parents=True, exist_ok=True)
    with jax.profiler.trace(str(folder)):
        for i in range(2):
            with jax.profiler.StepTraceAnnotation("train_step", step_num=i):
                state, _ = compiled(state, dev_batch)
                jax.block_until_ready(state)


@command
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="3dmatch", help="config preset (default 3dmatch)")
    add_pair_arg(p)
    p.add_argument("--repeats", type=positive_int, default=3, help="timed steps per variant (median; default 3)")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    p.add_argument("--at-step", type=nonneg_int, default=None,
                   help="the optimizer step the timed step is at (loss warm-ups; default: the first at which "
                        "every scheduled term has its full weight, so PGMO and FGMO run)")
    p.add_argument("--stages", action="store_true",
                   help="also time each stage of the step compiled alone, forward and backward (a table)")
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="write a jax.profiler trace of two full steps into DIR")
    p.add_argument("--per-solver", action="store_true",
                   help="also time the step without PGMO and without FGMO alone (two more compiles): pgmo_s and "
                        "fgmo_s = full step minus the step without that solver (forward + backward)")
    p.add_argument("--ablation", action="store_true",
                   help="time the four variants of experiments.ablation instead (baseline, pgm, mbm, full: its "
                        "loss switches, the fine circle loss where L_mbm is off), each against the baseline")
    add_verbose_arg(p)
    args = p.parse_args(argv)
    if args.ablation and args.per_solver:
        p.error("--ablation and --per-solver time different variant sets: pick one")
    pair = pair_file(args.pair)
    cfg = get_config(args.preset)
    source = sources.NpzPairSource([pair])
    ladder = loader.calibrate_budget_ladder(source, cfg.data, training=False, num_classes=1, margin=1.0)
    batch = loader.make_batch(source[0], cfg.data, training=False, ladder=ladder)
    lengths = batch.lengths
    results = {"preset": cfg.name, "pair": pair.name, "points_per_level_ref": lengths[0].tolist(),
               "budget": list(batch.budget()), "devices": str(jax.devices()[0].device_kind), "variants": {}}
    variants = variant_configs(cfg, args.per_solver, args.ablation)
    at = solvers_running_step(cfg) if args.at_step is None else args.at_step
    results["at_step"] = at
    steps = {}
    for name, c in variants:
        results["variants"][name], steps[name] = time_variant(c, batch, args.repeats, at)
    v = results["variants"]
    full, base = v["full"], v["baseline" if args.ablation else "no_solvers"]
    results["solver_share"] = max(0.0, (full["step_s"] - base["step_s"]) / full["step_s"])
    if args.per_solver:
        results["pgmo_s"] = max(0.0, full["step_s"] - v["no_pgmo"]["step_s"])
        results["fgmo_s"] = max(0.0, full["step_s"] - v["no_fgmo"]["step_s"])
    if args.ablation:  # each variant's extra cost over the baseline (L_mbm's replaces the fine circle loss's)
        results["over_baseline_s"] = {name: r["step_s"] - base["step_s"] for name, r in v.items()}
    results["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    if args.stages:
        results["stages"] = time_stages(cfg, source, ladder, args.repeats)
    if args.profile is not None:
        write_trace(steps["full"], args.profile)
        results["trace"] = str(args.profile)
    print(f"train step on {pair.name} ({cfg.name} preset, at step {at}), ref points per level "
          f"{lengths[0].tolist()}, budget {list(batch.budget())}")
    print(f"{'variant':<12}{'compile s':>11}{'step s':>9}{'step CPU s':>12}{'loss':>9}{'temp GB':>9}")
    for name, r in results["variants"].items():
        print(f"{name:<12}{r['compile_s']:>11.1f}{r['step_s']:>9.2f}{r['step_cpu_s']:>12.2f}{r['loss']:>9.3f}"
              f"{r['temp_gb']:>9.2f}")
    print(f"share of the step in PGMO + FGMO: {100 * results['solver_share']:.1f}%   "
          f"peak RSS {results['peak_rss_gb']:.2f} GB")
    if args.ablation:
        print("over the ablation's baseline: " + ", ".join(
            f"{name} {1000 * d:+.0f} ms ({100 * d / base['step_s']:+.0f} %)"
            for name, d in results["over_baseline_s"].items() if name != "baseline"))
    if args.per_solver:
        print(f"PGMO {1000 * results['pgmo_s']:.0f} ms, FGMO {1000 * results['fgmo_s']:.0f} ms per step "
              "(forward + backward; paper Table IV, TITAN RTX: PGMO 150 ms, FGMO 90 ms)")
    if args.stages:
        print_stages(results["stages"], full["step_s"])
    if args.profile is not None:
        print(f"trace of two full steps: {args.profile}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
