"""Benchmark the host data pipeline: pyramid + labels of one real 3DMatch pair, and loader throughput.

    python -m experiments.bench_pipeline [--json PATH] [--repeats 15] [--pair 7-scenes-redkitchen__0__1]

Needs ``shared/data/3dmatch`` (or ``$GMONET_SHARED_DATA``). Prints a table; ``--json`` writes pyramid_ms,
labels_ms, pad_ms, total_ms, cpu_ms (medians over repeats; cpu_ms = process CPU time per pair, robust to other
load on the machine; cpu_pyramid_ms / cpu_labels_ms / cpu_pad_ms per stage; the pyramid stage also builds each
cloud's superpoint patches beside its pyramid, patches_in_pyramid_ms), the 1-min load average,
per-level counts, loader_pairs_per_s (after the first batch), loader_startup_s and the number of distinct
shapes seen.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

from experiments.common import add_pair_arg, add_verbose_arg, command, lazy, nonneg_int, pair_file, positive_int
from gmonet_jax.config import get_config
from gmonet_jax.paths import shared_data_dir

loader, pyramid = lazy("gmonet_jax.data.loader"), lazy("gmonet_jax.data.pyramid")
sources = lazy("gmonet_jax.data.sources")


@command
def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_pipeline", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--repeats", type=positive_int, default=15, help="timed builds of the pair (median; default 15)")
    add_pair_arg(ap)
    ap.add_argument("--preset", default="3dmatch", help="config preset whose data settings apply (default 3dmatch)")
    ap.add_argument("--workers", type=nonneg_int, default=2, help="loader workers for the throughput run (default 2)")
    ap.add_argument("--loader-epochs", type=positive_int, default=2,
                    help="epochs over the shared pairs for the loader throughput (default 2)")
    ap.add_argument("--backend", default="grain", choices=("grain", "threads"),
                    help="loader backend: grain worker processes or a thread pool (default grain)")
    add_verbose_arg(ap)
    args = ap.parse_args(argv)

    root = shared_data_dir()
    if root is None or not (root / "3dmatch").is_dir():
        sys.exit("bench_pipeline: needs shared/data/3dmatch (set GMONET_SHARED_DATA to the shared data folder)")
    cfg = get_config(args.preset).data
    source = sources.NpzPairSource(root / "3dmatch")  # the loader's epochs
    sample = sources.NpzPairSource([pair_file(args.pair)])[0]

    # single pair latency (eval mode: no augmentation, so the counts are the reference's)
    loader.make_batch(sample, cfg, training=False, threads=True)  # warm-up (numba compile / cache load)
    tm, rows = loader.Timings(), []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        batch = loader.make_batch(sample, cfg, training=False, threads=True, timings=tm)
        rows.append((tm.pyramid, tm.labels, tm.pad, time.perf_counter() - t0, time.process_time() - c0,
                     tm.cpu_pyramid, tm.cpu_labels, tm.cpu_pad, tm.patches))
    med = [1000 * statistics.median(r[k] for r in rows) for k in range(9)]

    # loader throughput over the real pairs (training mode: augmentation on)
    # (worker start-up - a Python process per worker importing the package - is timed separately)
    pair_loader = loader.PairLoader(source, cfg, training=True, seed=0, num_workers=args.workers, backend=args.backend)
    shapes, n = set(), 0
    t0 = time.perf_counter()
    t_first = None
    for _ in range(args.loader_epochs):
        for b in pair_loader:
            shapes.add(b.budget())
            n += 1
            if t_first is None:
                t_first = time.perf_counter()
    loader_rate = (n - 1) / max(time.perf_counter() - t_first, 1e-9)
    pair_loader.close()

    res = {
        "pair": args.pair, "preset": args.preset, "repeats": args.repeats,
        "pyramid_ms": med[0], "labels_ms": med[1], "pad_ms": med[2], "total_ms": med[3], "cpu_ms": med[4],
        "cpu_pyramid_ms": med[5], "cpu_labels_ms": med[6], "cpu_pad_ms": med[7], "patches_in_pyramid_ms": med[8],
        "load_average_1min": os.getloadavg()[0],
        "pyramid_labels_ms": 1000 * statistics.median(r[0] + r[1] for r in rows),
        "ref_level_counts": batch.lengths[0].tolist(), "src_level_counts": batch.lengths[1].tolist(),
        "budget": list(batch.budget()), "ladder_size": len(pyramid.budget_ladder(cfg)),
        "loader_pairs_per_s": loader_rate, "loader_workers": args.workers, "loader_pairs": n,
        "loader_backend": args.backend, "loader_startup_s": t_first - t0,
        "distinct_shapes_per_epoch": len(shapes),
        "neighbor_backend": "numba grid" if pyramid._grid_radius_neighbors is not None else "cKDTree",
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    print(f"{'metric':<28}{'value':>24}")
    for k in ("pyramid_ms", "patches_in_pyramid_ms", "labels_ms", "pad_ms", "total_ms", "pyramid_labels_ms",
              "cpu_ms", "cpu_pyramid_ms", "cpu_labels_ms", "cpu_pad_ms", "loader_pairs_per_s", "loader_startup_s",
              "load_average_1min"):
        print(f"{k:<28}{res[k]:>24.1f}")
    for k in ("ref_level_counts", "src_level_counts", "budget", "distinct_shapes_per_epoch", "neighbor_backend"):
        print(f"{k:<28}{str(res[k]):>24}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
