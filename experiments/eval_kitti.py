"""Evaluate registration on KITTI odometry (paper Table III): RR (RRE < 5 deg and RTE < 2 m), RRE (deg), RTE (cm).

Examples::

    python -m experiments.eval_kitti --features fpfh --pairs ../shared/data/kitti/pairs --json fpfh_kitti.json
    python -m experiments.eval_kitti --features fpfh --data-root data/KITTI --split test
    python -m experiments.eval_kitti --features fpfh --synthetic                  # the synthetic LiDAR test split
    python -m experiments.eval_kitti --checkpoint runs/train_kitti --synthetic

Data (one of): ``--pairs`` a folder of <scene>__<ref_id>__<src_id>.npz pair files (raw velodyne xyz; they are
grid-subsampled at the preset's voxel, 0.3 m); ``--data-root`` a KITTI odometry root (``sequences/<NN>/velodyne``
+ ``poses/<NN>.txt`` + ``sequences/<NN>/calib.txt``, the standard >= 10 m pairs from the GT poses, or
GeoTransformer's ``downsampled/`` + ``metadata/<split>.pkl``); ``--synthetic [ROOT]`` the synthetic outdoor
dataset (procedural streets, simulated 64-beam LiDAR; generated into the user cache when absent).

Protocol (reference-notes sec. 3): interest points sampled by score, feature nearest neighbours, Open3D RANSAC
with distance 0.3 m, ransac_n 4, 5000 samples (preset ``kitti``). Features come from ``fpfh`` (Open3D FPFH at
``--fpfh-voxel``) or the network (``--checkpoint``, through the same provider factory as ``eval_3dmatch``). The JSON
has the ``eval_3dmatch`` layout (``results.<samples>.{RR, RR_pairs, RRE, RTE}``, RTE in metres as there) plus
``RTE_cm`` per sample count; ``RR_pairs`` (over all pairs) is the paper's KITTI RR.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.common import (
    add_distributed_args,
    check_output_file,
    command,
    json_ready,
    lazy,
    nonneg_float,
    nonneg_int_list,
    number,
    positive_float,
    positive_int,
    write_json,
)
from experiments.eval_3dmatch import (
    add_feature_args,
    add_output_args,
    add_ransac_args,
    config_mismatches,
    joined_run,
    load_provider_factory,
    protocol_settings,
)
from gmonet_jax.config import get_config, with_learned_eval

checkpoints, versus = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.versus")
pyramid, sources = lazy("gmonet_jax.data.pyramid"), lazy("gmonet_jax.data.sources")
synthetic = lazy("gmonet_jax.data.synthetic")
registration, evaluation = lazy("gmonet_jax.registration"), lazy("gmonet_jax.registration.evaluate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.eval_kitti", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("data (one of --pairs / --data-root / --synthetic)")
    src.add_argument("--pairs", type=Path, help="folder of <scene>__<ref_id>__<src_id>.npz pair files with raw "
                     "velodyne xyz (e.g. ../shared/data/kitti/pairs)")
    src.add_argument("--data-root", type=Path, help="KITTI odometry root: raw (sequences/<NN>/velodyne, "
                     "poses/<NN>.txt, calib) or GeoTransformer downsampled (downsampled/ + metadata/)")
    src.add_argument("--synthetic", nargs="?", const="", default=None, metavar="ROOT",
                     help="the synthetic outdoor LiDAR dataset at ROOT (default: the user cache, generated "
                          "when absent)")
    src.add_argument("--split", default="test", choices=["train", "val", "test"],
                     help="split of --data-root / --synthetic (default test: sequences 08-10)")
    src.add_argument("--sequences", type=nonneg_int_list, default=None,
                     help="comma-separated sequence numbers instead of the split's (raw layout)")
    src.add_argument("--limit", type=positive_int, default=None, help="evaluate only the first N pairs (smoke runs)")
    add_feature_args(p, voxel_default=0.3,
                     checkpoint_note="its stored config must match --preset in the model fields")
    proto = p.add_argument_group("protocol")
    proto.add_argument("--preset", default=None,
                       help="config preset giving the input voxel and the RANSAC settings (default: kitti for "
                            "fpfh; the checkpoint's stored config with --checkpoint, which must otherwise match "
                            "the preset's model fields; calibrated neighbour limits come from the checkpoint)")
    proto.add_argument("--input-voxel", type=nonneg_float, default=None,
                       help="grid-subsample the raw clouds at this voxel (m) before describing them (default: the "
                            "preset's data.voxel_size, 0.3 for kitti; 0 keeps the clouds as stored)")
    add_ransac_args(proto, samples_default="5000 for kitti")
    proto.add_argument("--ransac-distance", type=positive_float, default=None,
                       help="RANSAC inlier distance (m; default 0.3)")
    proto.add_argument("--ransac-n", type=number(int, minimum=3), default=None,
                       help="correspondences per RANSAC hypothesis (default 4)")
    add_output_args(p)
    add_distributed_args(p)
    return p


class Voxelized:
    """A pair source whose clouds are grid-subsampled (barycentres) at ``voxel`` m when read."""

    def __init__(self, source, voxel: float):
        self.source, self.voxel = source, float(voxel)

    def __len__(self) -> int:
        return len(self.source)

    def describe(self, i: int) -> dict:
        return dict(self.source.describe(i), benchmark="KITTI")

    def __getitem__(self, i: int):
        s = self.source[i]
        return s._replace(src=pyramid.grid_subsample(s.src, self.voxel), ref=pyramid.grid_subsample(s.ref, self.voxel),
                          meta=dict(s.meta, benchmark="KITTI"))


def kitti_layout(root: Path) -> str:
    """'raw' or 'downsampled' for a KITTI root; SystemExit naming the expected layout otherwise."""
    if (root / "sequences").is_dir():
        return "raw"
    if (root / "downsampled").is_dir() and (root / "metadata").is_dir():
        return "downsampled"
    raise SystemExit(f"--data-root {root}: not a KITTI odometry root.\n{sources.KITTI_LAYOUT}")


def load_pairs(args, voxel: float, log=print):
    """(pair source, label) for the data options; clouds come out at ``voxel`` (0: as stored)."""
    given = [x is not None for x in (args.pairs, args.data_root, args.synthetic)]
    if sum(given) != 1:
        raise SystemExit("give exactly one of --pairs DIR, --data-root DIR or --synthetic [ROOT]")
    if args.pairs is not None:
        source, label = sources.NpzPairSource(args.pairs), f"KITTI pairs {args.pairs}"
        if voxel:
            source = Voxelized(source, voxel)
    elif args.data_root is not None:
        layout = kitti_layout(args.data_root)
        source = sources.KittiSource(args.data_root, args.split, layout=layout, voxel_size=voxel or None,
                                     sequences=args.sequences)
        label = f"KITTI {args.split}"
    else:
        root = synthetic.lidar.ensure_default_dataset(Path(args.synthetic) if args.synthetic else None,
                                                      progress=not args.no_progress)
        log(f"[data] synthetic KITTI-layout dataset: {root}")
        seqs = args.sequences or synthetic.lidar.split_sequences(root)[args.split]
        source = sources.KittiSource(root, args.split, layout="raw", voxel_size=voxel or None, sequences=seqs)
        label = f"synthetic KITTI {args.split}"
    n = len(source) if args.limit is None else min(args.limit, len(source))
    if n == 0:
        raise SystemExit(f"no pairs found ({label})")
    return sources.SubsetSource(source, range(n)), label


def kitti_table(report) -> str:
    """Paper Table III layout: RR (%), RRE (deg), RTE (cm) per sample count, plus IR and FMR."""
    cols = [evaluation.samples_label(n) for n in report.samples]
    s = {evaluation.samples_label(n): report.summary(n) for n in report.samples}
    rows = [("RR (%)", "RR_pairs", 100.0), ("RRE (deg)", "RRE", 1.0), ("RTE (cm)", "RTE", 100.0),
            ("IR (%)", "IR", 100.0), ("FMR (%)", "FMR", 100.0)]
    lines = [f"{report.benchmark} | features {report.features} | {len(report.pair_names)} pairs | "
             f"seeds {list(report.seeds)} | estimator {report.estimator}",
             f"{'# samples':<12}" + "".join(f"{c:>10}" for c in cols)]
    for label, key, scale in rows:
        lines.append(f"{label:<12}" + "".join(f"{s[c][key] * scale:>10.2f}" for c in cols))
    return "\n".join(lines)


def load_model(checkpoint: Path, preset: str | None):
    """(params, config) of a checkpoint; with ``preset``, the checkpoint must match it (network fields)."""
    if not checkpoint.exists():
        raise SystemExit(f"--checkpoint {checkpoint}: no such file or folder")
    params, ckpt_cfg = checkpoints.load_params(checkpoint)
    if preset is None:
        return params, ckpt_cfg
    cfg = _preset(preset)
    if not cfg.data.neighbor_limits:  # the preset calibrates them from data: take the checkpoint's
        cfg = cfg.replace(data=cfg.data.replace(neighbor_limits=ckpt_cfg.data.neighbor_limits))
    diffs = config_mismatches(ckpt_cfg, cfg)
    if diffs:
        raise SystemExit(f"--checkpoint {checkpoint} does not match --preset {preset}:\n  " + "\n  ".join(diffs))
    # the preset's protocol; learned settings (an imported model's dustbin score) stay the checkpoint's
    return params, ckpt_cfg.replace(eval=with_learned_eval(cfg.eval, ckpt_cfg.eval))


def _preset(name: str):
    try:
        return get_config(name)
    except ValueError as e:
        raise SystemExit(f"--preset: {e}") from None


@command
def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    check_output_file(args.json, "--json")  # before the evaluation, not after it
    primary = joined_run(args, "experiments.eval_kitti", argv)
    features = args.features or ("model" if args.checkpoint is not None else "fpfh")
    if features == "model":
        if args.checkpoint is None:
            raise SystemExit("--features model needs --checkpoint CKPT (or use --features fpfh)")
        params, cfg = load_model(args.checkpoint, args.preset)
        describe = load_provider_factory(args.provider)(params, cfg)
    else:
        if args.checkpoint is not None:
            print("note: --features fpfh ignores --checkpoint", file=sys.stderr)
        cfg = _preset(args.preset or "kitti")
        describe = registration.FPFHDescriber(args.fpfh_voxel, normals=args.fpfh_normals)
    ev = protocol_settings(args, cfg, features)
    voxel = cfg.data.voxel_size if args.input_voxel is None else args.input_voxel
    if voxel < 0:
        raise SystemExit(f"--input-voxel must be >= 0, got {voxel}")
    if features == "model" and voxel != cfg.data.voxel_size:
        print(f"note: --input-voxel {voxel} differs from the model's data.voxel_size {cfg.data.voxel_size}",
              file=sys.stderr)
    try:
        pairs, label = load_pairs(args, voxel)
        report = registration.evaluate(pairs, describe, ev, benchmark=label, criterion="kitti", seeds=args.seeds,
                                       features_name=features, progress=not args.no_progress and primary)
    except (FileNotFoundError, ValueError) as e:  # bad files / pairs: one clear line
        raise SystemExit(f"error: {e}") from None
    result = versus.kitti_results(report)
    if not primary:  # the pairs were split over the processes; process 0 reports and writes
        return result
    print(kitti_table(report))
    if args.json is not None:
        write_json(args.json, json_ready(result), indent=2)
    return result


if __name__ == "__main__":
    main()
