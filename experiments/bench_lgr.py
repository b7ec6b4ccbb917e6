"""Local-to-global registration on the device: seconds per pair one at a time vs batched (vmap) over B pairs.

    python -m experiments.bench_lgr --checkpoint runs/train_3dmatch [--pairs DIR | --data-root DIR] [--batch 32]

The network outputs of ``--batch`` pairs (padded to one budget) are computed first; then, with the evaluation
settings that eval_3dmatch (the 3DMatch protocol's) or eval_kitti (a KITTI checkpoint's own) would use,
``registration.device.register_lgr`` (``--grouping``: consistency groups of fine matches, or coarse matches ->
per-patch OT; then LGR) is timed per pair in a loop of
jitted calls and as one ``jax.vmap`` over the stacked pairs, in wall-clock and in CPU seconds (all threads of the
process). ``--vs-ransac`` also times the protocol's RANSAC (matching + Open3D, the protocol's sample count and
iterations) on the same network outputs, RANSAC and LGR alternating pair by pair, so the box's drift cancels in
the ratio. Prints a table; ``--json`` writes it. RR of LGR against RANSAC comes from
``eval_3dmatch --estimator lgr|ransac`` (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from experiments.common import add_verbose_arg, check_output_file, command, lazy, positive_int
from experiments.eval_3dmatch import protocol_eval

checkpoints, inference = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.inference")
loader, sources = lazy("gmonet_jax.data.loader"), lazy("gmonet_jax.data.sources")
synthetic = lazy("gmonet_jax.data.synthetic")
gmonet = lazy("gmonet_jax.model.gmonet")
device, evaluation = lazy("gmonet_jax.registration.device"), lazy("gmonet_jax.registration.evaluate")
lgr, ransac = lazy("gmonet_jax.registration.lgr"), lazy("gmonet_jax.registration.ransac")
jax, jnp = lazy("jax"), lazy("jax.numpy")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_lgr", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="orbax workdir / step folder or .npz export")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--pairs", type=Path, help="folder of npz pair files (default: the synthetic test split)")
    src.add_argument("--data-root", type=Path, help="3DMatch root in the GeoTransformer layout (test split)")
    p.add_argument("--batch", type=positive_int, default=32, help="pairs per batched call (default 32)")
    p.add_argument("--grouping", choices=("consistency", "patches", "reference"), default=None,
                   help="LGR's groups (eval.lgr_grouping; default: the checkpoint's config)")
    p.add_argument("--repeats", type=positive_int, default=3, help="timed repetitions (median; default 3)")
    p.add_argument("--vs-ransac", action="store_true",
                   help="also time RANSAC on the same outputs, alternating with LGR pair by pair")
    p.add_argument("--json", type=Path, help="write the results here")
    add_verbose_arg(p)
    return p


def _source(args):
    if args.pairs is not None:
        return sources.NpzPairSource(args.pairs)
    if args.data_root is not None:
        return sources.ThreeDMatchSource(args.data_root, "test", benchmark="3DMatch")
    return sources.ThreeDMatchSource(synthetic.ensure_default_dataset(), "test", benchmark="3DMatch")


@command
def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    check_output_file(args.json, "--json")
    params, cfg = checkpoints.load_params(args.checkpoint)
    if cfg.data.dataset != "kitti":  # the 3DMatch protocol's settings, as eval_3dmatch takes them (eval_kitti
        cfg = cfg.replace(eval=protocol_eval(cfg, "3dmatch"))  # keeps a KITTI checkpoint's own, and so do we)
    if args.grouping is not None:
        cfg = cfg.replace(eval=cfg.eval.replace(lgr_grouping=args.grouping))
    source = _source(args)
    source = sources.SubsetSource(source, range(min(args.batch, len(source))))
    n = len(source)
    ladder = loader.calibrate_budget_ladder(source, cfg.data, training=False, num_pairs=n, num_classes=1, margin=1.0)
    batches = [loader.make_batch(source[i], cfg.data, training=False, ladder=ladder) for i in range(n)]
    budget = tuple(max(v) for v in zip(*(b.budget() for b in batches), strict=True))  # one shape for all
    batches = [loader.repad_batch(b, budget, cfg.data.fine_level) for b in batches]
    stacked = jax.tree.map(jnp.asarray, loader.stack_batches(batches))
    apply = jax.jit(jax.vmap(lambda b: gmonet.apply(params, b, cfg.model)))
    outs = jax.block_until_ready(apply(stacked))
    ec, fl = cfg.eval, cfg.model.fine_level
    lgr_cfg = lgr.LGRConfig.from_eval(ec)
    single = jax.jit(lambda o, p, ln: device.register_lgr(o, p, ln, fl, lgr_cfg)[0].transform)
    batched = jax.jit(jax.vmap(lambda o, p, ln: device.register_lgr(o, p, ln, fl, lgr_cfg)[0].transform))
    pick = lambda i: jax.tree.map(lambda x: x[i], (outs, stacked.patches, stacked.lengths))  # noqa: E731
    parts = [pick(i) for i in range(n)]
    jax.block_until_ready(single(*parts[0]))
    jax.block_until_ready(batched(outs, stacked.patches, stacked.lengths))
    loop_t, loop_cpu, batch_t = [], [], []
    for _ in range(args.repeats):
        wall, cpu = _timed(lambda: [jax.block_until_ready(single(*part)) for part in parts])
        loop_t.append(wall / n)
        loop_cpu.append(cpu / n)
        batch_t.append(_timed(lambda: jax.block_until_ready(batched(outs, stacked.patches, stacked.lengths)))[0] / n)
    dev = jax.devices()[0]
    res = {"checkpoint": str(args.checkpoint), "preset": cfg.name, "pairs": n, "budget": list(budget),
           "grouping": ec.lgr_grouping, "num_coarse": ec.lgr_num_coarse, "patch_k": cfg.data.patch_k,
           "candidates": ec.lgr_candidates, "candidate_by": ec.lgr_candidate_by, "match_to": ec.lgr_match_to,
           "seeds": ec.lgr_seeds, "device": dev.device_kind,
           "loop_s_per_pair": statistics.median(loop_t), "loop_cpu_s_per_pair": statistics.median(loop_cpu),
           "vmap_s_per_pair": statistics.median(batch_t)}
    res["speedup"] = res["loop_s_per_pair"] / res["vmap_s_per_pair"]
    if args.vs_ransac:
        res["vs_ransac"] = _vs_ransac(parts, single, ec, args.repeats)
    groups = (f"{ec.lgr_seeds} consistency groups from {ec.lgr_candidates} candidates per cloud "
              f"({ec.lgr_candidate_by}, matched to {ec.lgr_match_to})"
              if ec.lgr_grouping == "consistency" else
              f"{ec.lgr_num_coarse} superpoint matches x patches of {cfg.data.patch_k}")
    print(f"LGR on {n} pairs ({cfg.name}, {groups}, budget {list(budget)}, {dev.device_kind}):")
    print(f"  one pair at a time  {1000 * res['loop_s_per_pair']:8.1f} ms per pair "
          f"({1000 * res['loop_cpu_s_per_pair']:.1f} ms CPU)")
    print(f"  vmap over {n:<3} pairs {1000 * res['vmap_s_per_pair']:8.1f} ms per pair  ({res['speedup']:.2f}x)")
    if args.vs_ransac:
        v = res["vs_ransac"]
        print(f"RANSAC ({v['samples']} samples, {v['iterations']} iterations) vs LGR, alternating pair by pair "
              f"(medians over {v['registrations']} registrations):")
        print(f"  {'':8s} {'wall ms':>9s} {'CPU ms':>9s}")
        for name in ("ransac", "lgr"):
            print(f"  {name:8s} {1000 * v[name + '_s']:9.1f} {1000 * v[name + '_cpu_s']:9.1f}")
        print(f"  RANSAC / LGR: {v['wall_ratio']:.1f}x wall-clock, {v['cpu_ratio']:.1f}x CPU")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return res


def _timed(fn, *args, **kwargs) -> tuple[float, float]:
    """Run ``fn(*args, **kwargs)``; (wall-clock seconds, CPU seconds of the process, all threads)."""
    t, c = time.perf_counter(), time.process_time()
    fn(*args, **kwargs)
    return time.perf_counter() - t, time.process_time() - c


def _vs_ransac(parts, single, ec, repeats: int) -> dict:
    """RANSAC (the protocol's matching + Open3D) and LGR on the same outputs (``parts``: per pair, the arguments
    of ``single``, outputs first), alternating pair by pair: medians of wall-clock and CPU seconds per
    registration, and their ratios."""
    settings = ransac.RansacSettings.from_eval(ec)
    samples = int(max(ec.samples))
    descs = [inference.outputs_description(part[0]) for part in parts]
    evaluation.register_description(descs[0], samples, settings, mutual=ec.mutual, seed=0)  # Open3D's first call
    times = {"ransac": [], "lgr": []}  # (wall, CPU) per registration
    for rep in range(repeats):
        for k, (desc, part) in enumerate(zip(descs, parts, strict=True)):
            times["ransac"].append(_timed(evaluation.register_description, desc, samples, settings, mutual=ec.mutual,
                                          seed=rep * len(parts) + k))
            times["lgr"].append(_timed(lambda p: jax.block_until_ready(single(*p)), part))
    res = {"samples": samples, "iterations": settings.iterations, "registrations": len(times["lgr"])}
    for name, rows in times.items():
        res[name + "_s"] = statistics.median(w for w, _ in rows)
        res[name + "_cpu_s"] = statistics.median(c for _, c in rows)
    res["wall_ratio"] = res["ransac_s"] / res["lgr_s"]
    res["cpu_ratio"] = res["ransac_cpu_s"] / res["lgr_cpu_s"]
    return res


if __name__ == "__main__":
    main()
