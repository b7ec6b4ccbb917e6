"""Generate the synthetic outdoor benchmark (procedural streets, simulated 64-beam LiDAR) in the KITTI layout.

Examples::

    python -m experiments.make_synthetic_kitti --default                    # the default dataset, user cache
    python -m experiments.make_synthetic_kitti --out /tmp/skitti --length 120 --azimuth-res 0.4
    python -m experiments.make_synthetic_kitti --out /tmp/skitti --train 0,1,2 --val 6 --test 8,9 --all-frames

Read the result with ``gmonet_jax.data.synthetic.lidar.kitti_source(<out>, split)`` (a
``KittiSource(layout="raw")`` over the split's sequences) or ``python -m experiments.eval_kitti --synthetic <out>``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from experiments.common import (
    add_verbose_arg,
    comma_list,
    command,
    lazy,
    nonneg_float,
    nonneg_int,
    positive_float,
    positive_int,
)
from gmonet_jax.data.synthetic.config import DEFAULT_LIDAR_CONFIG

L = lazy("gmonet_jax.data.synthetic.lidar")

_seqs = comma_list(int, "sequence numbers", minimum=0, allow_empty=True)


def parse_args(argv=None) -> argparse.Namespace:
    d, dl = DEFAULT_LIDAR_CONFIG, DEFAULT_LIDAR_CONFIG.lidar
    p = argparse.ArgumentParser(prog="python -m experiments.make_synthetic_kitti", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="dataset root to create (must not exist)")
    p.add_argument("--default", action="store_true", help="generate/reuse the default dataset in the user cache "
                   "($GMONET_CACHE or ~/.cache/gmonet_jax) - what train_kitti uses; ignores the size options")
    p.add_argument("--seed", type=nonneg_int, default=d.seed, help="master seed; same seed -> byte-identical files")
    p.add_argument("--train", type=_seqs, default=d.train_sequences, help="training sequences (KITTI 0-5)")
    p.add_argument("--val", type=_seqs, default=d.val_sequences, help="validation sequences (KITTI 6-7)")
    p.add_argument("--test", type=_seqs, default=d.test_sequences, help="test sequences (KITTI 8-10)")
    p.add_argument("--length", type=positive_float, default=d.sequence_length, help="metres driven per sequence")
    p.add_argument("--spacing", type=positive_float, default=d.frame_spacing, help="metres between frames (KITTI ~1)")
    p.add_argument("--azimuth-res", type=positive_float, default=dl.azimuth_resolution_deg,
                   help="horizontal resolution in degrees (0.2-0.4 gives ~30-90k points per scan)")
    p.add_argument("--beams", type=positive_int, default=dl.num_beams, help="number of lasers (rings)")
    p.add_argument("--max-range", type=positive_float, default=dl.max_range, help="maximum range (m)")
    p.add_argument("--range-noise", type=nonneg_float, default=dl.range_noise, help="range noise sigma (m)")
    p.add_argument("--all-frames", action="store_true",
                   help="write every frame's scan, not only those in a standard pair")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose_arg(p)
    return p.parse_args(argv)


@command
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.default == (args.out is not None):
        raise SystemExit("give exactly one of --out DIR or --default")
    t0 = time.time()
    if args.default:
        root = L.ensure_default_dataset(seed=args.seed, progress=not args.no_progress)
    else:
        try:
            lidar = DEFAULT_LIDAR_CONFIG.lidar.replace(azimuth_resolution_deg=args.azimuth_res, num_beams=args.beams,
                                                       max_range=args.max_range, range_noise=args.range_noise)
            cfg = DEFAULT_LIDAR_CONFIG.replace(seed=args.seed, train_sequences=args.train, val_sequences=args.val,
                                               test_sequences=args.test, sequence_length=args.length,
                                               frame_spacing=args.spacing, write_all_frames=args.all_frames,
                                               lidar=lidar)
            root = L.generate_dataset(args.out, cfg, progress=not args.no_progress)
        except (ValueError, FileExistsError) as e:
            raise SystemExit(f"error: {e}") from None
    info = L.read_info(root)
    pts = [n for s in info["sequences"].values() for n in s["points_per_scan"]]
    print(json.dumps({"root": str(root), "pairs": info["pairs"], "splits": info["splits"],
                      "scans": len(pts), "mean_points_per_scan": round(sum(pts) / max(len(pts), 1)),
                      "seconds": round(time.time() - t0, 1)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
