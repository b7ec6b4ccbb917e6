"""Register your own two point clouds: SRC is moved onto REF; prints the 4x4 transform (src -> ref).

Reads .ply / .pcd / .xyz (text x y z [...]) / .npy / .bin (KITTI float32 x y z i) / .pth. Without
--checkpoint it uses the FPFH baseline (Open3D) and says so. Scale mismatches between the clouds (e.g. one in
millimetres) or a voxel that does not fit the data are detected and reported before any registration.

Example::

    python -m experiments.register scan_a.ply scan_b.ply --voxel 0.025 --out T.txt --plot before_after.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.register", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="source cloud (moved onto REF)")
    p.add_argument("ref", type=Path, help="reference cloud")
    p.add_argument("--checkpoint", type=Path, help="trained GMONet checkpoint; without it FPFH is used")
    p.add_argument("--provider", default=None, help="MODULE:FUNC model feature-provider factory "
                   "(default: experiments.eval_3dmatch.DEFAULT_MODEL_PROVIDER)")
    p.add_argument("--preset", default="3dmatch",
                   help="config preset for RANSAC settings and the checkpoint check (3dmatch, kitti; default 3dmatch)")
    p.add_argument("--voxel", type=float, default=0.025, help="FPFH voxel size in the clouds' unit (default 0.025 m)")
    p.add_argument("--samples", type=int, default=0,
                   help="interest points per cloud before matching (0: all described points; default 0)")
    p.add_argument("--mutual", action="store_true", help="keep only mutual nearest-neighbour feature matches")
    p.add_argument("--distance", type=float, default=None,
                   help="RANSAC inlier distance (default: the preset's, 0.05 m for 3dmatch, 0.3 m for kitti)")
    p.add_argument("--iterations", type=int, default=None, help="RANSAC iterations (default: the preset's, 50000)")
    p.add_argument("--ransac-n", type=int, default=None,
                   help="correspondences per RANSAC hypothesis (default: the preset's, 3 for 3dmatch, 4 for kitti)")
    p.add_argument("--icp", action="store_true", help="refine with point-to-point ICP on the full clouds")
    p.add_argument("--seed", type=int, default=0, help="seed of sampling and RANSAC (default 0)")
    p.add_argument("--src-scale", type=float, default=1.0, help="multiply SRC coordinates by this (e.g. 0.001 for mm)")
    p.add_argument("--ref-scale", type=float, default=1.0, help="multiply REF coordinates by this")
    p.add_argument("--ignore-scale-mismatch", action="store_true",
                   help="register even when the two clouds' extents differ by more than 5x")
    p.add_argument("--out", type=Path, help="save the 4x4 transform as text (numpy.savetxt)")
    p.add_argument("--plot", type=Path, help="save a before/after picture (PNG)")
    return p


def read_cloud(path: Path) -> np.ndarray:
    """(N, 3) float32 points from any supported file; errors name the file."""
    from gmonet_jax.data.io import check_points, load_points

    if path.suffix.lower() == ".xyz":
        if not path.is_file():
            raise FileNotFoundError(f"point cloud file not found: {path}")
        text = path.read_text(errors="replace")
        if not any(ln.strip() and not ln.lstrip().startswith("#") for ln in text.splitlines()):
            raise ValueError(f"{path}: empty point cloud file")
        try:
            pts = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
        except ValueError as e:
            raise ValueError(f"{path}: unreadable .xyz text ({e})") from None
        return check_points(pts, name=str(path))
    return load_points(path)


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


def main(argv: list[str] | None = None) -> np.ndarray:
    args = build_parser().parse_args(argv)
    from gmonet_jax.config import get_config
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.registration import FPFHDescriber, RansacSettings, alignment_fitness, register_description
    from gmonet_jax.registration.evaluate import check_description
    from gmonet_jax.registration.ransac import refine_icp
    from gmonet_jax.registration.units import scale_mismatch, voxel_problems

    try:
        cfg = get_config(args.preset)
    except ValueError as e:
        raise SystemExit(f"--preset: {e}") from None
    try:
        src = read_cloud(args.src) * np.float32(args.src_scale)
        ref = read_cloud(args.ref) * np.float32(args.ref_scale)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    print(f"src {args.src}: {len(src)} points, ref {args.ref}: {len(ref)} points")

    factor = scale_mismatch(src, ref)
    if factor is not None:
        msg = (f"scale mismatch: SRC is about {1 / factor:g}x the size of REF (e.g. millimetres vs metres); "
               f"rigid registration cannot fix this - rerun with --src-scale {factor * args.src_scale:g}")
        if not args.ignore_scale_mismatch:
            raise SystemExit("error: " + msg)
        print("warning: " + msg, file=sys.stderr)
    if args.checkpoint is None:
        for name, pts in (("src", src), ("ref", ref)):
            for m in voxel_problems(pts, args.voxel, name):
                print("warning: " + m, file=sys.stderr)

    if args.checkpoint is not None:
        from experiments.eval_3dmatch import DEFAULT_MODEL_PROVIDER, model_describer

        describe = model_describer(args.checkpoint, cfg, args.provider or DEFAULT_MODEL_PROVIDER)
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
        raise SystemExit(f"error: {e}") from None
    transform = reg.ransac.transform
    if not reg.ransac.found:
        print(f"warning: RANSAC found no hypothesis passing its checks in {settings.iterations} iterations "
              f"(ransac_n {settings.ransac_n}); the identity below is not an estimate. Too few correct feature "
              "matches: try --mutual, --ransac-n 3, more --iterations, or a trained --checkpoint", file=sys.stderr)
    if args.icp:
        transform = refine_icp(src, ref, transform, settings.distance)
    fitness, rmse = alignment_fitness(src, ref, transform, settings.distance)

    np.set_printoptions(precision=6, suppress=True)
    print("transform (src -> ref):")
    print(transform)
    print(f"RANSAC: {reg.ransac.num_inliers} / {reg.ransac.num_correspondences} feature matches agree with the "
          f"transform within {settings.distance:g} "
          f"({100 * reg.ransac.num_inliers / max(reg.ransac.num_correspondences, 1):.1f}%)")
    print(f"full clouds{' after ICP' if args.icp else ''}: {100 * fitness:.1f}% of src points within "
          f"{settings.distance:g} of ref (inlier RMSE {rmse:.4f})")
    if fitness < 0.05:
        print("warning: very few points agree after registration; the result is probably wrong "
              "(little overlap, wrong units or voxel)", file=sys.stderr)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(args.out, transform, fmt="%.8f")
        print(f"wrote {args.out}")
    if args.plot is not None:
        plot_before_after(src, ref, transform, args.plot, title=f"{args.src.name} -> {args.ref.name}")
        print(f"wrote {args.plot}")
    return transform


if __name__ == "__main__":
    main()
