"""Generate the synthetic indoor benchmark (procedural rooms, virtual depth camera) in the 3DMatch layout.

Examples::

    python -m experiments.make_synthetic --out /tmp/synth                 # the default demo dataset
    python -m experiments.make_synthetic --default                        # same, into the user cache
    python -m experiments.make_synthetic --out /tmp/s --scenes 2 --val-scenes 0 --test-scenes 1 --fragments 8
    python -m experiments.make_synthetic --out /tmp/synth --preview synth.png --stats stats.json
    python -m experiments.make_synthetic --out /tmp/synth --fpfh-check 20
    python -m experiments.make_synthetic --out /tmp/p --trajectory path --scene-style varied --stats
    python -m experiments.make_synthetic --out /tmp/world --preset world --workers 8  # 150/10/8 scenes, path

Presets (--preset; the size and camera options given beside one override it): ``default`` (the original
generator: a camera loop round box rooms, 10/2/4 scenes of 20 fragments), ``world`` (:data:`WORLD_CONFIG`:
a big training world of 150 train / 10 val / 8 test "varied" rooms, 30 fragments each along a hand-held path;
the indoor_cpu preset's) and ``demo`` (the same on 30 / 4 / 4 rooms: the main command's, cpu_demo's).

An existing complete dataset at ``--out`` is reused (not regenerated) for --preview / --stats / --fpfh-check
when it was made with the same settings; made with others (e.g. another --seed) it is refused (exit 2) unless
--overwrite, which regenerates it. A killed run leaves no dataset; its temporary folder is removed by the next.
--stats prints, per split and beside the real 3DMatch pairs in shared/data (and any --compare datasets), the
pairs per overlap band, their relative rotations (median / 90th percentile) and the points per fragment.
Read the result with ``gmonet_jax.data.sources.ThreeDMatchSource(<out>, split=...)``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from experiments.common import add_verbose_arg, command, lazy, nonneg_float, nonneg_int, positive_float, positive_int
from gmonet_jax.config import get_config
from gmonet_jax.data.synthetic.config import DEFAULT_CONFIG, SCENE_STYLES, TRAJECTORIES, WORLDS
from gmonet_jax.paths import shared_data_dir

syn, sources = lazy("gmonet_jax.data.synthetic"), lazy("gmonet_jax.data.sources")
registration = lazy("gmonet_jax.registration")
np = lazy("numpy")


PRESETS = WORLDS  # default, world (gmonet_jax.data.synthetic.WORLD_CONFIG)

# option -> SyntheticConfig field, for the options that set a field as given (None: take the preset's)
_FIELDS = {"seed": "seed", "scenes": "train_scenes", "val_scenes": "val_scenes", "test_scenes": "test_scenes",
           "fragments": "fragments_per_scene", "frames": "frames_per_fragment", "max_pairs": "max_pairs_per_band",
           "trajectory": "trajectory", "path_step": "path_step_m", "path_step_deg": "path_step_deg",
           "path_clearance": "path_clearance", "scene_style": "scene_style"}


def parse_args(argv=None) -> argparse.Namespace:
    d = DEFAULT_CONFIG
    p = argparse.ArgumentParser(prog="python -m experiments.make_synthetic", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="dataset root to create (must not exist unless it already holds a "
                   "complete synthetic dataset, which is then reused)")
    p.add_argument("--default", action="store_true", help="generate/reuse the --preset's dataset in the user cache "
                   "($GMONET_CACHE or ~/.cache/gmonet_jax) - what train_3dmatch uses (--preset NAME: what "
                   "data.synthetic_world = NAME trains on: demo for cpu_demo, world for indoor_cpu); ignores the "
                   "size options")
    p.add_argument("--preset", choices=sorted(PRESETS), default="default",
                   help="settings to start from (default: the original generator's); the options below override")
    p.add_argument("--seed", type=nonneg_int, help=f"master seed; same seed -> byte-identical files (default {d.seed})")
    p.add_argument("--scenes", type=positive_int, help=f"number of training scenes (default {d.train_scenes})")
    p.add_argument("--val-scenes", type=nonneg_int, help=f"number of validation scenes (default {d.val_scenes})")
    p.add_argument("--test-scenes", type=nonneg_int, help="number of test scenes (3DMatch / 3DLoMatch benchmark "
                   f"pairs with gt.log / gt.info; default {d.test_scenes})")
    p.add_argument("--fragments", type=positive_int, help=f"fragments per scene (default {d.fragments_per_scene})")
    p.add_argument("--frames", type=positive_int, help=f"depth frames fused per fragment (default "
                   f"{d.frames_per_fragment})")
    p.add_argument("--image-size", type=positive_int, nargs=2, metavar=("W", "H"),
                   help=f"depth image width and height (pixels; default {d.image_width} {d.image_height})")
    p.add_argument("--max-pairs", type=positive_int, help="at most this many pairs per scene and overlap band "
                   f"(default {d.max_pairs_per_band})")
    p.add_argument("--noise-scale", type=nonneg_float, default=1.0,
                   help=f"multiply the depth noise model sigma(z) = {d.noise_sigma0} + {d.noise_sigma_quad} "
                   "(z - 0.4)^2 m by this")
    p.add_argument("--trajectory", choices=TRAJECTORIES, help="camera trajectory: 'loop' (the original: round "
                   "the room, ~23 degrees between fragments) or 'path' (a slow hand-held walk through the free floor; "
                   f"default {d.trajectory})")
    p.add_argument("--path-step", type=positive_float, metavar="M", help="path: the most the camera travels "
                   f"between consecutive fragments (m; default {d.path_step_m})")
    p.add_argument("--path-step-deg", type=positive_float, metavar="DEG", help="path: the largest rotation "
                   f"between consecutive fragments (degrees; default {d.path_step_deg})")
    p.add_argument("--path-clearance", type=positive_float, metavar="M", help="path: distance kept from walls "
                   f"and furniture (m; default {d.path_clearance})")
    p.add_argument("--scene-style", choices=SCENE_STYLES, help="rooms: 'classic' (the original four layouts, "
                   "boxes) or 'varied' (L-shapes, columns, six layouts, a larger furniture catalogue, denser "
                   f"clutter; default {d.scene_style})")
    p.add_argument("--preview", type=Path, metavar="PNG", help="save a picture of a scene and two pairs")
    p.add_argument("--preview-scene", help="scene to preview (default: the first test scene)")
    p.add_argument("--stats", type=Path, metavar="JSON", nargs="?", const=Path("-"),
                   help="realism statistics of the splits beside the real 3DMatch pairs in shared/data (when "
                   "present): a table on stdout, and all numbers as JSON in the file (or on stdout when no file "
                   "is given)")
    p.add_argument("--compare", type=Path, metavar="DIR", action="append", default=[],
                   help="with --stats: also show the statistics of this existing synthetic dataset (read only; "
                   "repeatable), e.g. the default one in the user cache")
    p.add_argument("--fpfh-check", type=nonneg_int, metavar="N", default=0,
                   help="register N non-consecutive test pairs per benchmark with FPFH + RANSAC (the evaluation "
                   "harness, 5000 samples) and report registration recall, RRE, RTE, IR, FMR")
    p.add_argument("--overwrite", action="store_true",
                   help="regenerate an existing dataset at --out made with other settings (replaced only once the "
                        "new one is complete)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="generate scenes in this many processes (same files; default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose_arg(p)
    return p.parse_args(argv)


def build_config(args: argparse.Namespace) -> syn.SyntheticConfig:
    """The preset with the options given on the command line applied (raises the config's ValueError)."""
    base = PRESETS[args.preset]
    changes = {field: getattr(args, opt) for opt, field in _FIELDS.items() if getattr(args, opt) is not None}
    if args.image_size is not None:
        changes["image_width"], changes["image_height"] = args.image_size
    changes["noise_sigma0"] = base.noise_sigma0 * args.noise_scale
    changes["noise_sigma_quad"] = base.noise_sigma_quad * args.noise_scale
    return base.replace(**changes)


def _changed_fields(old: dict, cfg: syn.SyntheticConfig) -> list[tuple[str, object, object]]:
    """(field, value there, value asked) for every setting in which the info file's config ``old`` differs from
    ``cfg``; a field an info file leaves out is at its default (:meth:`SyntheticConfig.to_dict`)."""
    def fields(c):
        return {f.name: list(v) if isinstance(v := getattr(c, f.name), tuple) else v for f in dataclasses.fields(c)}

    there, asked = fields(DEFAULT_CONFIG) | old, fields(cfg)
    return [(k, there.get(k), asked.get(k)) for k in sorted(set(there) | set(asked)) if there.get(k) != asked.get(k)]


def split_statistics(root: Path) -> dict:
    """{synthetic_<split>: :func:`~gmonet_jax.data.synthetic.synthetic_statistics`} of the splits of ``root`` that
    have pairs."""
    counts = json.loads((root / syn.INFO_FILE).read_text())["pairs"]
    have = {"test": counts["3DMatch"] + counts["3DLoMatch"], "train": counts["train"], "val": counts["val"]}
    return {f"synthetic_{split}": syn.synthetic_statistics(root, split) for split in ("test", "train", "val")
            if have[split]}


def stats_table(rows: dict[str, dict]) -> str:
    """A text table, one row per statistics dict (:func:`split_statistics` entries, ``real_statistics``): pairs,
    relative rotation median / 90th percentile and translation median per band, points per fragment, overlap."""
    cols = [("pairs hi/lo", lambda s: f"{s['bands']['3DMatch']['pairs']}/{s['bands']['3DLoMatch']['pairs']}")]
    for band, tag in (("3DMatch", "hi"), ("3DLoMatch", "lo")):
        cols += [(f"rot {tag} med/p90", lambda s, b=band: f"{s['bands'][b]['rotation_median_deg']:.1f}/"
                  f"{s['bands'][b]['rotation_p90_deg']:.1f}"),
                 (f"t {tag} med", lambda s, b=band: f"{s['bands'][b]['translation_median_m']:.2f}")]
    cols += [("points med [min, max]", lambda s: f"{s['points_median']:.0f} [{s['points_min']}, {s['points_max']}]"),
             ("planar", lambda s: f"{s['planar_fraction_mean']:.2f}"),
             ("overlap", lambda s: f"{s['overlap_mean']:.2f}")]
    cells = [[name, *(fmt(st) for _, fmt in cols)] for name, st in rows.items()]
    head = ["", *(c[0] for c in cols)]
    widths = [max(len(r[k]) for r in [head, *cells]) for k in range(len(head))]
    lines = ["  ".join(v.ljust(w) if k == 0 else v.rjust(w) for k, (v, w) in enumerate(zip(r, widths, strict=True)))
             for r in [head, *cells]]
    return "\n".join([*lines, "(hi: 3DMatch band, lo: 3DLoMatch band; rotations in degrees, translations in m)"])


def fpfh_check(root: Path, num_pairs: int, seed: int = 0, samples: int = 5000) -> dict:
    """FPFH + RANSAC through the evaluation harness (``gmonet_jax.registration.evaluate``, 3DMatch preset: 5 cm
    RANSAC, 50k iterations, gt.info criterion) on ``num_pairs`` non-consecutive test pairs of each benchmark,
    spread evenly over the pair list. Returns {benchmark: {pairs, RR, RRE, RTE, IR, FMR}}."""
    ev = get_config("3dmatch").eval.replace(samples=(samples,))
    out = {}
    for bench in ("3DMatch", "3DLoMatch"):
        src = sources.ThreeDMatchSource(root, split=bench)
        cand = [k for k in range(len(src)) if src.describe(k)["src_id"] > src.describe(k)["ref_id"] + 1]
        pick = [cand[k] for k in np.linspace(0, len(cand) - 1, min(num_pairs, len(cand))).round().astype(int)]
        report = registration.evaluate([src[k] for k in pick], registration.FPFHDescriber(), ev, benchmark=bench,
                                       gt_info=registration.GtInfoLookup(root / "metadata" / "benchmarks"),
                                       seeds=(seed,), features_name="fpfh", progress=False)
        summ = report.summary(samples)
        out[bench] = {"pairs": len(pick), **{k: summ[k] for k in ("RR", "RR_pairs", "RRE", "RTE", "IR", "FMR")}}
    return out


@command
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.default:
        t0 = time.perf_counter()
        seed = PRESETS[args.preset].seed if args.seed is None else args.seed
        root = syn.ensure_default_dataset(args.out, seed=seed, progress=not args.no_progress,
                                          config=PRESETS[args.preset], workers=args.workers)
        print(f"{args.preset} synthetic dataset: {root} ({time.perf_counter() - t0:.1f} s)")
    elif args.out is None:
        print("error: give --out DIR (or --default)", file=sys.stderr)
        return 2
    else:
        root = args.out
        try:
            cfg = build_config(args)
        except (TypeError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        old = json.loads((root / syn.INFO_FILE).read_text())["config"] if syn.is_complete(root) else None
        if old is not None and old == cfg.to_dict():
            print(f"reusing the existing synthetic dataset at {root}")
        elif old is not None and not args.overwrite:
            changed = _changed_fields(old, cfg)
            raise SystemExit(f"--out {root} holds a synthetic dataset generated with other settings "
                             f"({', '.join(f'{k}: {a!r} there, {b!r} asked' for k, a, b in changed)})"
                             "; pass --overwrite to regenerate it, or choose another --out")
        else:
            if root.exists() and old is None and any(root.iterdir()):
                raise SystemExit(f"--out {root} exists and is not a synthetic dataset; choose another --out")
            if root.exists() and old is None:
                root.rmdir()
            t0 = time.perf_counter()
            syn.generate_dataset(root, cfg, progress=not args.no_progress, replace=old is not None,
                                 workers=args.workers)
            print(f"wrote {root} in {time.perf_counter() - t0:.1f} s")
    info = json.loads((root / syn.INFO_FILE).read_text())
    print("pairs:", info["pairs"])
    if args.preview:
        print("preview:", syn.render_preview(root, args.preview, args.preview_scene))
    if args.stats:
        stats = split_statistics(root)
        columns = {f"{root.name}:{k.replace('synthetic_', '')}": v for k, v in stats.items()}
        for other in args.compare:
            if not syn.is_complete(other):
                raise SystemExit(f"--compare {other}: not a complete synthetic dataset")
            theirs = split_statistics(other)
            stats[f"compare:{other}"] = theirs
            columns |= {f"{other.name}:{k.replace('synthetic_', '')}": v for k, v in theirs.items()}
        stats["planar_definition"] = f"surface variation of {syn.PLANAR_K}-NN < {syn.PLANAR_THRESHOLD}"
        shared = shared_data_dir()
        if shared is not None and (shared / "3dmatch").is_dir():
            stats["real_3dmatch"] = columns["real 3DMatch"] = syn.real_statistics(shared / "3dmatch")
        print(stats_table(columns))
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
