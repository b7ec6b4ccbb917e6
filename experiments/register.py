"""Register your own two point clouds: SRC is moved onto REF; prints the 4x4 transform (src -> ref).

Reads .ply / .pcd / .xyz (text x y z [...]) / .npy / .bin (KITTI float32 x y z i) / .pth. Without
--checkpoint it uses the FPFH baseline (Open3D) and says so. Scale mismatches between the clouds (e.g. one in
millimetres) or a voxel that does not fit the data are detected and reported before any registration. The
clouds are read in float64 and centred on a common offset before the float32 computation, so georeferenced
coordinates (UTM, 5e6 m) keep their precision; the transform is given in the original frame. Points farther than
100x the cloud's 99th-percentile radius from its median are dropped as outliers, with a warning.

Exit status: 0 registered; 2 bad input or option (one message on stderr); 3 registration failed - RANSAC found
no hypothesis, fewer than --min-inliers feature matches agree with it, or under --min-fitness of SRC lies on
REF after it. A failed registration prints why and writes no --out file (--plot is still drawn, titled FAILED).

Example::

    python -m experiments.register scan_a.ply scan_b.ply --voxel 0.025 --out T.txt --plot before_after.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments.common import (
    add_verbose_arg,
    check_output_file,
    command,
    nonneg_int,
    number,
    positive_float,
    positive_int,
)

#: exit status of a registration that ran but failed (no hypothesis, too few inliers, too low fitness)
EXIT_FAILED = 3
#: fewest points per cloud worth registering
MIN_POINTS = 10


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.register", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="source cloud (moved onto REF)")
    p.add_argument("ref", type=Path, help="reference cloud")
    p.add_argument("--checkpoint", type=Path, help="trained GMONet checkpoint (orbax folder or .npz export); "
                   "without it FPFH is used")
    p.add_argument("--provider", default=None, help="MODULE:FUNC model feature-provider factory "
                   "(default: experiments.eval_3dmatch.DEFAULT_MODEL_PROVIDER)")
    p.add_argument("--preset", default="3dmatch",
                   help="config preset for RANSAC settings and the checkpoint check (3dmatch, kitti, "
                        "geotransformer_3dmatch, ...; default 3dmatch); 'checkpoint': the checkpoint's own config")
    p.add_argument("--voxel", type=positive_float, default=0.025,
                   help="FPFH voxel size in the clouds' unit (> 0; default 0.025 m)")
    p.add_argument("--samples", type=nonneg_int, default=0,
                   help="interest points per cloud before matching (0: all described points; default 0)")
    p.add_argument("--mutual", action="store_true", help="keep only mutual nearest-neighbour feature matches")
    p.add_argument("--distance", type=positive_float, default=None,
                   help="RANSAC inlier distance (> 0; default: the preset's, 0.05 m for 3dmatch, 0.3 m for kitti)")
    p.add_argument("--iterations", type=positive_int, default=None,
                   help="RANSAC iterations (>= 1; default: the preset's, 50000)")
    p.add_argument("--ransac-n", type=number(int, minimum=3), default=None,
                   help="correspondences per RANSAC hypothesis (>= 3; default: the preset's, 3 for 3dmatch, 4 for "
                        "kitti)")
    p.add_argument("--min-inliers", type=positive_int, default=10,
                   help="fewest feature matches that must agree with the transform for success (default 10; a "
                        "hypothesis always agrees with its own --ransac-n matches)")
    p.add_argument("--min-fitness", type=number(float, minimum=0, maximum=1), default=0.05,
                   help="smallest fraction of SRC points within --distance of REF after registration for success "
                        "(0..1; default 0.05)")
    p.add_argument("--icp", action="store_true", help="refine with point-to-point ICP on the full clouds")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of sampling and RANSAC (default 0)")
    p.add_argument("--src-scale", type=positive_float, default=1.0,
                   help="multiply SRC coordinates by this (e.g. 0.001 for mm)")
    p.add_argument("--ref-scale", type=positive_float, default=1.0, help="multiply REF coordinates by this")
    p.add_argument("--ignore-scale-mismatch", action="store_true",
                   help="register even when the two clouds' extents differ by more than 5x")
    p.add_argument("--out", type=Path, help="save the 4x4 transform as text (numpy.savetxt); not written when the "
                   "registration fails")
    p.add_argument("--plot", type=Path, help="save a before/after picture (PNG)")
    add_verbose_arg(p)
    return p


def read_cloud(path: Path) -> np.ndarray:
    """(N, 3) float64 points from any supported file (float64 keeps georeferenced coordinates); errors name
    the file."""
    from gmonet_jax.data.io import load_points

    return load_points(path, dtype=np.float64)


def plot_before_after(src, ref, transform, path: Path, title: str = "") -> None:
    """Two panels (before / after), points projected on the reference cloud's two main axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gmonet_jax.geometry import apply_transform

    rng = np.random.default_rng(0)

    def sub(p, n=15000):
        return p[rng.choice(len(p), n, replace=False)] if len(p) > n else p

    center = ref.mean(axis=0)
    _, _, vt = np.linalg.svd(sub(ref) - center, full_matrices=False)
    axes = vt[:2].T  # (3, 2) the two principal directions of ref

    fig, panels = plt.subplots(1, 2, figsize=(12, 6))
    for ax, moved, name in ((panels[0], src, "before"), (panels[1], apply_transform(src, transform), "after")):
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


def load_inputs(args) -> tuple[np.ndarray, np.ndarray]:
    """Both clouds in float64, scaled, outliers dropped, checked for size and scale (errors name the problem)."""
    from gmonet_jax.registration.units import drop_far_outliers, scale_mismatch

    clouds = []
    for name, path, scale in (("SRC", args.src, args.src_scale), ("REF", args.ref, args.ref_scale)):
        pts = read_cloud(path) * scale
        pts, message = drop_far_outliers(pts, f"{name} {path}")
        if message:
            print("warning: " + message, file=sys.stderr)
        if len(pts) < MIN_POINTS:
            raise SystemExit(f"{name} {path} has {len(pts)} valid point(s); registration needs at least {MIN_POINTS} "
                             "per cloud")
        clouds.append(pts)
    src, ref = clouds
    print(f"src {args.src}: {len(src)} points, ref {args.ref}: {len(ref)} points")
    factor = scale_mismatch(src, ref)
    if factor is not None:
        msg = (f"scale mismatch: SRC is about {1 / factor:g}x the size of REF (e.g. millimetres vs metres); "
               f"rigid registration cannot fix this - rerun with --src-scale {factor * args.src_scale:g}")
        if not args.ignore_scale_mismatch:
            raise SystemExit(msg)
        print("warning: " + msg, file=sys.stderr)
    return src, ref


@command
def main(argv: list[str] | None = None) -> np.ndarray:
    args = build_parser().parse_args(argv)
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.registration import FPFHDescriber, RansacSettings, alignment_fitness, register_description
    from gmonet_jax.registration.evaluate import check_description
    from gmonet_jax.registration.ransac import refine_icp
    from gmonet_jax.registration.units import common_offset, robust_extent, uncentre_transform, voxel_problems

    check_output_file(args.out, "--out")
    check_output_file(args.plot, "--plot")
    from experiments.eval_3dmatch import resolve_preset

    cfg, check = resolve_preset(args.preset, args.checkpoint)
    src64, ref64 = load_inputs(args)
    offset = common_offset(ref64, src64)
    src, ref = (src64 - offset).astype(np.float32), (ref64 - offset).astype(np.float32)
    if np.abs(offset).max() > 1e4:
        print(f"note: coordinates centred on ({', '.join(f'{v:.3f}' for v in offset)}) in float64 before the float32 "
              "computation; the transform is given in the original frame")
    if args.checkpoint is None:
        for name, pts in (("src", src), ("ref", ref)):
            for m in voxel_problems(pts, args.voxel, name):
                print("warning: " + m, file=sys.stderr)
            cells = float(np.ptp(pts, axis=0).max()) / args.voxel
            if cells > 1e6:
                raise SystemExit(f"--voxel {args.voxel:g} is too small for {name} (extent {robust_extent(pts):.4g}, "
                                 f"{cells:.3g} voxels across); give the voxel in the clouds' unit")

    if args.checkpoint is not None:
        from experiments.eval_3dmatch import DEFAULT_MODEL_PROVIDER, model_describer

        describe = model_describer(args.checkpoint, cfg if check else None, args.provider or DEFAULT_MODEL_PROVIDER)
        print(f"features: GMONet checkpoint {args.checkpoint}")
    else:
        describe = FPFHDescriber(args.voxel)
        print(f"features: FPFH baseline (no --checkpoint given), voxel {args.voxel:g}")

    sample = PairSample(src=src, ref=ref, transform=np.eye(4), meta={"scene": "", "src_id": -1, "ref_id": -1,
                                                                     "path": f"{args.src} -> {args.ref}"})
    overrides = {}
    if args.distance is not None:
        overrides["distance"] = args.distance
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.ransac_n is not None:
        overrides["ransac_n"] = args.ransac_n
    settings = RansacSettings.from_eval(cfg.eval, **overrides)
    try:
        desc = check_description(describe(sample), "input clouds")
        reg = register_description(desc, args.samples or None, settings, mutual=args.mutual, seed=args.seed)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    centred = reg.ransac.transform
    if args.icp and reg.ransac.found:
        centred = refine_icp(src, ref, centred, settings.distance)
    fitness, rmse = alignment_fitness(src, ref, centred, settings.distance)
    transform = uncentre_transform(centred, offset)

    failures = []
    if not reg.ransac.found:
        failures.append(f"RANSAC found no hypothesis passing its checks in {settings.iterations} iterations "
                        f"(ransac_n {settings.ransac_n})")
    else:
        if reg.ransac.num_inliers < args.min_inliers:
            failures.append(f"only {reg.ransac.num_inliers} feature matches agree with the best hypothesis "
                            f"(--min-inliers {args.min_inliers})")
        if fitness < args.min_fitness:
            failures.append(f"only {100 * fitness:.1f}% of SRC lies within {settings.distance:g} of REF after it "
                            f"(--min-fitness {args.min_fitness:g})")

    np.set_printoptions(precision=6, suppress=True)
    print("transform (src -> ref):" if not failures else "best hypothesis (src -> ref; NOT a registration):")
    print(transform)
    print(f"RANSAC: {reg.ransac.num_inliers} / {reg.ransac.num_correspondences} feature matches agree with the "
          f"transform within {settings.distance:g} "
          f"({100 * reg.ransac.num_inliers / max(reg.ransac.num_correspondences, 1):.1f}%)")
    print(f"full clouds{' after ICP' if args.icp else ''}: {100 * fitness:.1f}% of src points within "
          f"{settings.distance:g} of ref (inlier RMSE {rmse:.4f})")
    if args.plot is not None:
        title = f"{args.src.name} -> {args.ref.name}" + ("   FAILED" if failures else "")
        plot_before_after(src, ref, centred, args.plot, title=title)
        print(f"wrote {args.plot}")
    if failures:
        print("registration FAILED: " + "; ".join(failures) + ". Too few correct feature matches: little overlap, "
              "wrong units or voxel; try --mutual, more --iterations or a trained --checkpoint"
              + (f". --out {args.out} was not written" if args.out is not None else ""), file=sys.stderr)
        raise SystemExit(EXIT_FAILED)
    if args.out is not None:
        np.savetxt(args.out, transform, fmt="%.17g")  # exact float64: georeferenced translations are large
        print(f"wrote {args.out}")
    return transform


if __name__ == "__main__":
    main()
