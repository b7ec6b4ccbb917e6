"""Generate the synthetic indoor benchmark (procedural rooms, virtual depth camera) in the 3DMatch layout.

Examples::

    python -m experiments.make_synthetic --out /tmp/synth                 # the default demo dataset
    python -m experiments.make_synthetic --default                        # same, into the user cache
    python -m experiments.make_synthetic --out /tmp/s --scenes 2 --val-scenes 0 --test-scenes 1 --fragments 8
    python -m experiments.make_synthetic --out /tmp/synth --preview synth.png --stats stats.json
    python -m experiments.make_synthetic --out /tmp/synth --fpfh-check 20

An existing complete dataset at ``--out`` is reused (not regenerated) for --preview / --stats / --fpfh-check
when it was made with the same settings; made with others (e.g. another --seed) it is refused (exit 2) unless
--overwrite, which regenerates it. A killed run leaves no dataset; its temporary folder is removed by the next.
Read the result with ``gmonet_jax.data.sources.ThreeDMatchSource(<out>, split=...)``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments.common import add_verbose_arg, command, nonneg_float, nonneg_int, positive_int
from gmonet_jax.data import synthetic as syn

# Heavy imports (JAX, the package's models and solvers, open3d, matplotlib) are made inside the functions that
# use them, so that --help and a bad option answer at once (about 0.25 s): see experiments/__init__.py.


def parse_args(argv=None) -> argparse.Namespace:
    d = syn.DEFAULT_CONFIG
    p = argparse.ArgumentParser(prog="python -m experiments.make_synthetic", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="dataset root to create (must not exist unless it already holds a "
                   "complete synthetic dataset, which is then reused)")
    p.add_argument("--default", action="store_true", help="generate/reuse the default dataset in the user cache "
                   "($GMONET_CACHE or ~/.cache/gmonet_jax) - what train_3dmatch uses; ignores the size options")
    p.add_argument("--seed", type=nonneg_int, default=d.seed, help="master seed; same seed -> byte-identical files")
    p.add_argument("--scenes", type=positive_int, default=d.train_scenes, help="number of training scenes")
    p.add_argument("--val-scenes", type=nonneg_int, default=d.val_scenes, help="number of validation scenes")
    p.add_argument("--test-scenes", type=nonneg_int, default=d.test_scenes,
                   help="number of test scenes (3DMatch / 3DLoMatch benchmark pairs with gt.log / gt.info)")
    p.add_argument("--fragments", type=positive_int, default=d.fragments_per_scene, help="fragments per scene")
    p.add_argument("--frames", type=positive_int, default=d.frames_per_fragment, help="depth frames fused per fragment")
    p.add_argument("--image-size", type=positive_int, nargs=2, metavar=("W", "H"),
                   default=(d.image_width, d.image_height), help="depth image width and height (pixels)")
    p.add_argument("--max-pairs", type=positive_int, default=d.max_pairs_per_band,
                   help="at most this many pairs per scene and overlap band")
    p.add_argument("--noise-scale", type=nonneg_float, default=1.0,
                   help=f"multiply the depth noise model sigma(z) = {d.noise_sigma0} + {d.noise_sigma_quad} "
                   "(z - 0.4)^2 m by this")
    p.add_argument("--preview", type=Path, metavar="PNG", help="save a picture of a scene and two pairs")
    p.add_argument("--preview-scene", help="scene to preview (default: the first test scene)")
    p.add_argument("--stats", type=Path, metavar="JSON", nargs="?", const=Path("-"),
                   help="realism statistics of the test split beside the real 3DMatch pairs in shared/data "
                   "(when present); written to JSON (or printed when no file is given)")
    p.add_argument("--fpfh-check", type=nonneg_int, metavar="N", default=0,
                   help="register N non-consecutive test pairs per benchmark with FPFH + RANSAC (the evaluation "
                   "harness, 5000 samples) and report registration recall, RRE, RTE, IR, FMR")
    p.add_argument("--overwrite", action="store_true",
                   help="regenerate an existing dataset at --out made with other settings (replaced only once the "
                        "new one is complete)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose_arg(p)
    return p.parse_args(argv)


def fpfh_check(root: Path, num_pairs: int, seed: int = 0, samples: int = 5000) -> dict:
    """FPFH + RANSAC through the evaluation harness (``gmonet_jax.registration.evaluate``, 3DMatch preset: 5 cm
    RANSAC, 50k iterations, gt.info criterion) on ``num_pairs`` non-consecutive test pairs of each benchmark,
    spread evenly over the pair list. Returns {benchmark: {pairs, RR, RRE, RTE, IR, FMR}}."""
    from gmonet_jax.config import get_config
    from gmonet_jax.data.sources import ThreeDMatchSource
    from gmonet_jax.registration.evaluate import evaluate
    from gmonet_jax.registration.fpfh import FPFHDescriber
    from gmonet_jax.registration.metrics import GtInfoLookup

    ev = get_config("3dmatch").eval.replace(samples=(samples,))
    out = {}
    for bench in ("3DMatch", "3DLoMatch"):
        src = ThreeDMatchSource(root, split=bench)
        cand = [k for k in range(len(src)) if src.describe(k)["src_id"] > src.describe(k)["ref_id"] + 1]
        pick = [cand[k] for k in np.linspace(0, len(cand) - 1, min(num_pairs, len(cand))).round().astype(int)]
        report = evaluate([src[k] for k in pick], FPFHDescriber(), ev, benchmark=bench,
                          gt_info=GtInfoLookup(root / "metadata" / "benchmarks"), seeds=(seed,),
                          features_name="fpfh", progress=False)
        summ = report.summary(samples)
        out[bench] = {"pairs": len(pick), **{k: summ[k] for k in ("RR", "RR_pairs", "RRE", "RTE", "IR", "FMR")}}
    return out


@command
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.default:
        t0 = time.perf_counter()
        root = syn.ensure_default_dataset(args.out, seed=args.seed, progress=not args.no_progress)
        print(f"default synthetic dataset: {root} ({time.perf_counter() - t0:.1f} s)")
    elif args.out is None:
        print("error: give --out DIR (or --default)", file=sys.stderr)
        return 2
    else:
        root = args.out
        d = syn.DEFAULT_CONFIG
        try:
            cfg = d.replace(seed=args.seed, train_scenes=args.scenes, val_scenes=args.val_scenes,
                            test_scenes=args.test_scenes, fragments_per_scene=args.fragments,
                            frames_per_fragment=args.frames, image_width=args.image_size[0],
                            image_height=args.image_size[1], max_pairs_per_band=args.max_pairs,
                            noise_sigma0=d.noise_sigma0 * args.noise_scale,
                            noise_sigma_quad=d.noise_sigma_quad * args.noise_scale)
        except (TypeError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        old = json.loads((root / syn.INFO_FILE).read_text())["config"] if syn.is_complete(root) else None
        if old is not None and old == cfg.to_dict():
            print(f"reusing the existing synthetic dataset at {root}")
        elif old is not None and not args.overwrite:
            changed = sorted(k for k in old if old[k] != cfg.to_dict().get(k))
            raise SystemExit(f"--out {root} holds a synthetic dataset generated with other settings "
                             f"({', '.join(f'{k}: {old[k]!r} there, {cfg.to_dict().get(k)!r} asked' for k in changed)})"
                             "; pass --overwrite to regenerate it, or choose another --out")
        else:
            if root.exists() and old is None and any(root.iterdir()):
                raise SystemExit(f"--out {root} exists and is not a synthetic dataset; choose another --out")
            if root.exists() and old is None:
                root.rmdir()
            t0 = time.perf_counter()
            syn.generate_dataset(root, cfg, progress=not args.no_progress, replace=old is not None)
            print(f"wrote {root} in {time.perf_counter() - t0:.1f} s")
    info = json.loads((root / syn.INFO_FILE).read_text())
    print("pairs:", info["pairs"])
    if args.preview:
        print("preview:", syn.render_preview(root, args.preview, args.preview_scene))
    if args.stats:
        from gmonet_jax.paths import shared_data_dir

        counts = info["pairs"]
        have = {"train": counts["train"], "val": counts["val"], "test": counts["3DMatch"] + counts["3DLoMatch"]}
        stats = {f"synthetic_{split}": syn.synthetic_statistics(root, split) for split in ("test", "train")
                 if have[split]}
        stats["planar_definition"] = f"surface variation of {syn.PLANAR_K}-NN < {syn.PLANAR_THRESHOLD}"
        shared = shared_data_dir()
        if shared is not None and (shared / "3dmatch").is_dir():
            stats["real_3dmatch"] = syn.real_statistics(shared / "3dmatch")
        text = json.dumps(stats, indent=1, sort_keys=True)
        if str(args.stats) == "-":
            print(text)
        else:
            args.stats.write_text(text + "\n")
            print("stats:", args.stats)
    if args.fpfh_check:
        print("FPFH + RANSAC:", json.dumps(fpfh_check(root, args.fpfh_check, args.seed), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
