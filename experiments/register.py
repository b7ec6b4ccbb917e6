"""Register your own two point clouds: SRC is moved onto REF; prints the 4x4 transform (src -> ref).

Reads .ply / .pcd / .xyz (text x y z [...]) / .xyzn / .xyzrgb / .pts / .npy / .bin (KITTI float32 x y z i) /
.pth / .las / .laz (with the optional laspy). Without
--checkpoint it uses the FPFH baseline (Open3D) and says so. Scale mismatches between the clouds (e.g. one in
millimetres) or a voxel that does not fit the data are detected and reported before any registration. The
clouds are read in float64 and centred on a common offset before the float32 computation, so georeferenced
coordinates (UTM, 5e6 m) keep their precision; the transform is given in the original frame. Points farther than
100x the cloud's 99th-percentile radius from its median are dropped as outliers, with a warning.

Exit status: 0 registered; 2 bad input or option (one message on stderr); 3 registration failed - the estimator
found no hypothesis, or its estimate fails the acceptance test that judges RANSAC and LGR alike at the protocol's
distance (--ransac-distance, default the preset's): fewer than --min-inliers putative matches agree with it, they
are under --min-inlier-ratio of all matches, they lie on one plane (--min-spread), or under --min-fitness of SRC
lies on REF after it. A failed registration prints why and writes no --out / --save-aligned file (--plot and --json are
still written, marked FAILED / "found": false). The same registration from Python: ``gmonet_jax.register(src, ref)``.

Example::

    python -m experiments.register scan_a.ply scan_b.ply --fpfh-voxel 0.025 --out T.txt --plot before_after.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gmonet_jax
from experiments.common import (
    add_verbose_arg,
    check_checkpoint_arg,
    check_output_file,
    command,
    lazy,
    nonneg_int,
    positive_float,
    write_output,
)
from gmonet_jax.arguments import ESTIMATOR_NAMES, argparse_type

geometry = lazy("gmonet_jax.geometry")
data_io = lazy("gmonet_jax.data.io")
np = lazy("numpy")
matplotlib, plt = lazy("matplotlib"), lazy("matplotlib.pyplot")
o3d = lazy("open3d")


#: exit status of a registration that ran but failed (no hypothesis, too few inliers, too low fitness)
EXIT_FAILED = 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.register", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="source cloud (moved onto REF)")
    p.add_argument("ref", type=Path, help="reference cloud")
    p.add_argument("--checkpoint", type=Path, help="trained GMONet checkpoint (orbax folder, .npz export, or the name "
                   "of a model shipped with the package: indoor); "
                   "without it FPFH is used")
    p.add_argument("--provider", default=None, help="MODULE:FUNC model feature-provider factory "
                   "(default: experiments.eval_3dmatch.DEFAULT_MODEL_PROVIDER)")
    p.add_argument("--preset", default=None,
                   help="config preset for the RANSAC settings and the checkpoint check (3dmatch, kitti, "
                        "geotransformer_3dmatch, ...). Default: the checkpoint's own stored config with "
                        "--checkpoint, else 3dmatch")
    p.add_argument("--fpfh-voxel", type=argparse_type("voxel"), default=0.025,
                   help="FPFH voxel size in the clouds' unit (> 0; default 0.025 m)")
    p.add_argument("--samples", type=nonneg_int, default=0,
                   help="interest points per cloud before matching (0: all described points; default 0)")
    p.add_argument("--mutual", action="store_true", help="keep only mutual nearest-neighbour feature matches")
    p.add_argument("--ransac-distance", type=argparse_type("distance"), default=None,
                   help="RANSAC inlier distance and the acceptance test's, for both estimators (> 0; default: the "
                        "preset's, 0.05 m for 3dmatch, 0.3 m for kitti)")
    p.add_argument("--ransac-iterations", type=argparse_type("iterations"), default=None,
                   help="RANSAC iterations (>= 1; default: the preset's, 50000)")
    p.add_argument("--ransac-n", type=argparse_type("ransac_n"), default=None,
                   help="correspondences per RANSAC hypothesis (>= 3; default: the preset's, 3 for 3dmatch, 4 for "
                        "kitti)")
    p.add_argument("--min-inliers", type=argparse_type("min_inliers"), default=None,
                   help="fewest putative matches that must agree with the transform within --ransac-distance for "
                        "success (default: the preset's eval.min_inliers, 10)")
    p.add_argument("--min-inlier-ratio", type=argparse_type("min_inlier_ratio"), default=None,
                   help="smallest share of all putative matches that must agree (0..1; default: the preset's "
                        "eval.min_inlier_ratio, 0.002)")
    p.add_argument("--min-spread", type=argparse_type("min_spread"), default=None,
                   help="the agreeing matches' smallest principal spread over their largest (0..1; below it they "
                        "lie on one plane, which fixes no rigid transform; default: the preset's eval.min_spread, "
                        "0.1)")
    p.add_argument("--min-fitness", type=argparse_type("min_fitness"), default=None,
                   help="smallest fraction of SRC points within --ransac-distance of REF after registration for "
                        "success (0..1; default: the preset's eval.min_fitness, 0.05)")
    p.add_argument("--icp", action="store_true", help="refine with point-to-point ICP on the full clouds")
    p.add_argument("--estimator", choices=ESTIMATOR_NAMES, default="ransac",
                   help="ransac (default): sampled interest points + Open3D RANSAC; lgr: local-to-global "
                        "registration on the device from groups of length-consistent fine matches (needs --checkpoint)")
    p.add_argument("--rotation-search", type=int, choices=(1, 24, 60), default=None, metavar="K",
                   help="with --estimator lgr: also register SRC turned by each of the K = 24 (a cube's) or 60 (an "
                        "icosahedron's) rotations and keep the estimate with the most LGR inliers - for scans in "
                        "arbitrary frames, K network calls (1: off; default: the checkpoint's eval.rotation_search)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of sampling and RANSAC (default 0)")
    p.add_argument("--src-scale", type=positive_float, default=1.0,
                   help="multiply SRC coordinates by this (e.g. 0.001 for mm)")
    p.add_argument("--ref-scale", type=positive_float, default=1.0, help="multiply REF coordinates by this")
    p.add_argument("--ignore-scale-mismatch", action="store_true",
                   help="register even when the two clouds' extents differ by more than 5x")
    p.add_argument("--out", type=Path, help="save the 4x4 transform as text (numpy.savetxt); not written when the "
                   "registration fails")
    p.add_argument("--plot", type=Path, help="save a before/after picture (PNG)")
    p.add_argument("--json", type=Path, help="write the result as JSON: transformation, found / failure, fitness, "
                   "inlier RMSE, inliers, per-stage seconds, versions")
    p.add_argument("--save-aligned", type=Path, metavar="PATH.ply",
                   help="save both clouds in one coloured PLY (ref blue, src orange and moved); not written when "
                        "the registration fails")
    add_verbose_arg(p)
    return p


def read_cloud(path: Path) -> np.ndarray:
    """(N, 3) float64 points from any supported file (float64 keeps georeferenced coordinates); errors name
    the file."""
    return data_io.load_points(path, dtype=np.float64)


def plot_before_after(src, ref, transform, path: Path, title: str = "") -> None:
    """Two panels (before / after), points projected on the reference cloud's two main axes."""
    matplotlib.use("Agg")
    rng = np.random.default_rng(0)

    def sub(p, n=15000):
        return p[rng.choice(len(p), n, replace=False)] if len(p) > n else p

    center = ref.mean(axis=0)
    _, _, vt = np.linalg.svd(sub(ref) - center, full_matrices=False)
    axes = vt[:2].T  # (3, 2) the two principal directions of ref

    fig, panels = plt.subplots(1, 2, figsize=(12, 6))
    for ax, moved, name in ((panels[0], src, "before"), (panels[1], geometry.apply_transform(src, transform), "after")):
        r2, s2 = (sub(ref) - center) @ axes, (sub(moved) - center) @ axes
        ax.scatter(r2[:, 0], r2[:, 1], s=0.3, c="tab:blue", label="ref", alpha=0.5)
        ax.scatter(s2[:, 0], s2[:, 1], s=0.3, c="tab:orange", label="src", alpha=0.5)
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.legend(markerscale=20, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_aligned(path: Path, src: np.ndarray, ref: np.ndarray, transform: np.ndarray) -> None:
    """One PLY with both clouds: the reference in blue, the source (moved by ``transform``) in orange."""
    moved = src @ transform[:3, :3].T + transform[:3, 3]
    pts = np.concatenate([ref, moved]).astype(np.float64)
    colours = np.concatenate([np.tile([0.12, 0.47, 0.71], (len(ref), 1)), np.tile([1.0, 0.5, 0.05], (len(src), 1))])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.colors = o3d.utility.Vector3dVector(colours)
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise SystemExit(f"--save-aligned {path}: open3d could not write the file")


@command
def main(argv: list[str] | None = None) -> np.ndarray:
    args = build_parser().parse_args(argv)

    for path, option in ((args.out, "--out"), (args.plot, "--plot"), (args.json, "--json"),
                         (args.save_aligned, "--save-aligned")):
        check_output_file(path, option)
    if args.save_aligned is not None and args.save_aligned.suffix.lower() not in (".ply", ".pcd"):
        raise SystemExit(f"--save-aligned {args.save_aligned}: give a .ply or .pcd file")
    src = read_cloud(args.src) * args.src_scale
    ref = read_cloud(args.ref) * args.ref_scale
    print(f"src {args.src}: {len(src)} points, ref {args.ref}: {len(ref)} points")
    print("features: " + (f"GMONet checkpoint {args.checkpoint}" if args.checkpoint is not None
                          else f"FPFH baseline (no --checkpoint given), voxel {args.fpfh_voxel:g}"))
    if args.checkpoint is not None:
        check_checkpoint_arg(args.checkpoint)
    try:
        res = gmonet_jax.register(
            src, ref, checkpoint=args.checkpoint, voxel=args.fpfh_voxel, samples=args.samples or None, icp=args.icp,
            seed=args.seed, preset=args.preset, distance=args.ransac_distance, iterations=args.ransac_iterations,
            ransac_n=args.ransac_n, mutual=args.mutual, min_inliers=args.min_inliers, min_fitness=args.min_fitness,
            min_inlier_ratio=args.min_inlier_ratio, min_spread=args.min_spread,
            ignore_scale_mismatch=args.ignore_scale_mismatch, names=(f"SRC {args.src}", f"REF {args.ref}"),
            estimator=args.estimator, rotation_search=args.rotation_search)
    except ValueError as e:
        message = str(e)
        if message.startswith("scale mismatch"):
            factor = message.rsplit(" ", 1)[-1]
            message += f" - rerun with --src-scale {float(factor) * args.src_scale:g}"
        raise SystemExit(message.replace("the source", "SRC").replace("the target", "REF")) from None
    # res.notes (outliers dropped, implausible voxel) were logged as warnings by the library already
    if np.abs(src).max() > 1e4 or np.abs(ref).max() > 1e4:
        print("note: coordinates centred in float64 before the float32 computation; the transform is given in "
              "the original frame")
    transform = res.transformation
    np.set_printoptions(precision=6, suppress=True)
    print("transform (src -> ref):" if res.found else "best hypothesis (src -> ref; NOT a registration):")
    print(transform)
    print(f"{args.estimator.upper()}: {res.num_inliers} / {res.num_correspondences} putative matches agree with the "
          f"transform within {res.distance:g} ({100 * res.num_inliers / max(res.num_correspondences, 1):.1f}%)")
    print(f"full clouds{' after ICP' if args.icp else ''}: {100 * res.fitness:.1f}% of src points within "
          f"{res.distance:g} of ref (inlier RMSE {res.inlier_rmse:.4f})")
    if args.json is not None:
        write_output(args.json, json.dumps({**res.to_json(), "src": str(args.src), "ref": str(args.ref)}, indent=1),
                     "--json")
        print(f"wrote {args.json}")
    if args.plot is not None:
        offset = ref.mean(axis=0)
        centred = transform.copy()
        centred[:3, 3] = transform[:3, 3] + transform[:3, :3] @ offset - offset
        title = f"{args.src.name} -> {args.ref.name}" + ("" if res.found else "   FAILED")
        plot_before_after((src - offset).astype(np.float32), (ref - offset).astype(np.float32), centred, args.plot,
                          title=title)
        print(f"wrote {args.plot}")
    if not res.found:
        unwritten = [f"{o} {p}" for o, p in (("--out", args.out), ("--save-aligned", args.save_aligned))
                     if p is not None]
        hint = ("try --estimator ransac (or a longer-trained --checkpoint)" if args.estimator == "lgr" else
                "try --mutual, more --ransac-iterations or a trained --checkpoint")
        print(f"registration FAILED: {res.failure}. Too few correct feature matches: little overlap, wrong units or "
              f"voxel; {hint}" + (f". Not written: {', '.join(unwritten)}" if unwritten else ""), file=sys.stderr)
        raise SystemExit(EXIT_FAILED)
    if args.out is not None:
        text = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in transform) + "\n"  # np.savetxt's layout
        write_output(args.out, text, "--out")  # exact float64: georeferenced translations are large
        print(f"wrote {args.out}")
    if args.save_aligned is not None:
        save_aligned(args.save_aligned, src, ref, transform)
        print(f"wrote {args.save_aligned}")
    return transform


if __name__ == "__main__":
    main()
