"""Train GMONet on KITTI odometry (or, with no dataset, on the synthetic outdoor LiDAR dataset).

    python -m experiments.train_kitti                                  # synthetic streets, kitti_cpu preset
    python -m experiments.train_kitti --data-root data/KITTI           # the paper's settings (kitti preset)
    python -m experiments.train_kitti --workdir runs/k --resume        # continue a killed run exactly
    python -m experiments.train_kitti --preset kitti_tiny --max-steps 1   # a smoke run

Data: ``--data-root`` is a KITTI odometry root, raw (``sequences/<NN>/velodyne/<FFFFFF>.bin``,
``poses/<NN>.txt``, ``sequences/<NN>/calib.txt``; training on sequences 00-05 with the standard >= 10 m pairs,
validation on 06-07) or GeoTransformer's downsampled layout (``downsampled/`` + ``metadata/{train,val}.pkl``);
``--pairs`` a folder of <scene>__<ref>__<src>.npz pair files (raw velodyne xyz; trains and validates on them).
With neither, the synthetic outdoor dataset (procedural streets scanned by a simulated 64-beam spinning LiDAR,
written in the KITTI layout) is generated once into the user cache (or ``--synthetic-root``) and used; after
training the model is evaluated on its test split beside FPFH + RANSAC on the same pairs (KITTI criterion).

Presets (``gmonet_jax.config``): ``kitti`` = the paper's 5-stage model, and two reduced KITTI models:
``kitti_cpu`` (5 stages, 0.6 m input voxel, ~1/4 of the channels: minutes per epoch on a CPU) and ``kitti_tiny``
(3 stages, 1.2 m voxel, a few channels: smoke tests). Empty ``data.neighbor_limits`` (all
KITTI presets) are calibrated from the training pairs (80th percentile of the radius-neighbour counts).

Outputs in ``--workdir``: metrics.jsonl, curves.png, config.json (with the calibrated limits),
checkpoints/{latest,best}/<step>/, summary.json and (synthetic runs) eval.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.common import (
    add_training_args,
    build_config,
    check_workdir,
    command,
    first_on_primary,
    json_ready,
    kill_hook,
    lazy,
    nonneg_int,
    positive_int,
    shout,
    start_distributed,
)
from experiments.eval_kitti import Voxelized, kitti_layout
from gmonet_jax.common import quiet

checkpoints, distributed = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.distributed")
training, versus = lazy("gmonet_jax.train"), lazy("gmonet_jax.versus")
pyramid, sources = lazy("gmonet_jax.data.pyramid"), lazy("gmonet_jax.data.sources")
synthetic = lazy("gmonet_jax.data.synthetic")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train_kitti", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", type=Path, help="KITTI odometry root (raw or downsampled layout); "
                   "default: synthetic data")
    p.add_argument("--preset", default=None,
                   help="kitti | kitti_cpu | kitti_tiny | any gmonet_jax.config preset (default: kitti with "
                        "--data-root or --pairs, kitti_cpu otherwise)")
    p.add_argument("--val-pairs", type=nonneg_int, default=None, help="validate on at most N pairs (default: all)")
    p.add_argument("--val-rr-pairs", type=nonneg_int, default=0,
                   help="also register N validation pairs each epoch and report their recall (RANSAC; slow)")
    p.add_argument("--calibration-pairs", type=positive_int, default=20,
                   help="training pairs used to calibrate empty data.neighbor_limits (default 20)")
    p.add_argument("--eval-pairs", type=positive_int, default=None,
                   help="synthetic runs: evaluate on at most N test pairs (default: all)")
    add_training_args(p, "train_kitti", cache_what="LiDAR dataset")
    return p


class _Sources:
    """Builds the train / val / test sources once the input voxel (from the preset) is known."""

    def __init__(self, kind: str, root: Path | None):
        self.kind, self.root = kind, root

    def get(self, split: str, voxel: float):
        if self.kind == "pairs":
            return Voxelized(sources.NpzPairSource(self.root), voxel)
        if self.kind == "kitti":
            return sources.KittiSource(self.root, split, layout=kitti_layout(self.root), voxel_size=voxel)
        return synthetic.lidar.kitti_source(self.root, split, voxel_size=voxel)


def select_sources(args, log=print) -> tuple[_Sources, str]:
    """(source factory, default preset)."""
    if args.pairs is not None:
        if not args.pairs.is_dir():
            raise SystemExit(f"--pairs {args.pairs}: folder not found")
        return _Sources("pairs", args.pairs), "kitti"
    if args.data_root is not None:
        kitti_layout(args.data_root)  # clear error for a wrong folder
        return _Sources("kitti", args.data_root), "kitti"
    shout(["No KITTI dataset given (--data-root): training on the SYNTHETIC outdoor LiDAR dataset",
           "(procedural streets scanned by a simulated 64-beam LiDAR; numbers are not KITTI numbers).",
           "For the real benchmark: download KITTI odometry (velodyne, calib, poses) and pass",
           "  --data-root DIR   (DIR/sequences/<NN>/velodyne/*.bin, DIR/poses/<NN>.txt, calib.txt)"], log)
    root = synthetic.lidar.ensure_default_dataset(args.synthetic_root, progress=not args.no_progress)
    log(f"[data] synthetic KITTI-layout dataset: {root}")
    return _Sources("synthetic", root), "kitti_cpu"


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    code = start_distributed(args, "experiments.train_kitti", argv)
    if code is not None:
        return code
    primary = distributed.is_primary()
    say = print if primary else quiet
    # every option is parsed and checked before any work (data generation, calibration, compiling)
    real = args.pairs is not None or args.data_root is not None
    cfg = build_config(args.preset or ("kitti" if real else "kitti_cpu"), args.overrides, args.epochs)
    check_workdir(args)
    splits, _ = first_on_primary(lambda: select_sources(args, log=say))  # process 0 writes the synthetic data
    voxel = cfg.data.voxel_size
    train_src = splits.get("train", voxel)
    val_src = train_src if splits.kind == "pairs" else splits.get("val", voxel)
    if len(train_src) == 0:
        raise SystemExit("no training pairs found")
    if args.max_train_pairs is not None:
        cfg = cfg.replace(train=cfg.train.replace(train_pairs=args.max_train_pairs))
    cfg = pyramid.with_calibrated_limits(cfg, train_src, args.calibration_pairs, log=say)
    n_train = min(len(train_src), cfg.train.train_pairs or len(train_src))
    say(f"[train] preset {cfg.name}: {n_train} of {len(train_src)} training pairs, {len(val_src)} validation pairs, "
          f"{cfg.train.epochs} epochs, lr {cfg.train.learning_rate:g}, workdir {args.workdir}")
    try:
        summary = training.train_and_evaluate(
            cfg, args.workdir, training.TrainData(train_src, val_src if len(val_src) else None),
            training.RunOptions(resume=args.resume, max_steps=args.max_steps, num_workers=args.workers,
                                val_pairs=args.val_pairs, val_rr_pairs=args.val_rr_pairs,
                                progress=not args.no_progress, overwrite=args.overwrite,
                                on_step=kill_hook(args, distributed.process_index())))
    except training.TrainingStopped as e:
        print(f"[train] stopped: {e}", file=sys.stderr)
        return 2
    if splits.kind == "synthetic" and not args.no_eval:
        params, _, _ = checkpoints.load_checkpoint_params(args.workdir)
        summary["eval"] = versus.versus_fpfh_kitti(params, cfg, lambda voxel: splits.get("test", voxel),
                                                   args.eval_pairs, progress=not args.no_progress and primary, log=say)
        if primary:
            (args.workdir / "eval.json").write_text(json.dumps(json_ready(summary["eval"]), indent=1, default=str))
    if primary:
        (args.workdir / "summary.json").write_text(json.dumps(json_ready(summary), indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
