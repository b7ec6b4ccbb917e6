"""Train GMONet on 3DMatch (or, with no dataset, on the embedded synthetic indoor dataset).

    python -m experiments.train_3dmatch                                 # synthetic data, cpu_demo preset
    python -m experiments.train_3dmatch --data-root data/3DMatch        # the paper's settings (3dmatch preset)
    python -m experiments.train_3dmatch --workdir runs/x --resume       # continue a killed run exactly
    python -m experiments.train_3dmatch --preset test --max-steps 3     # a smoke run

Data: ``--data-root`` is a 3DMatch root in the GeoTransformer layout (data/train/<scene>/cloud_bin_N.pth +
metadata/{train,val}.pkl); ``--pairs`` a folder of <scene>__<ref>__<src>.npz pair files (trains and validates on
them). With neither, the synthetic indoor dataset (procedural rooms scanned by a virtual depth camera) is
generated once into the user cache (or ``--synthetic-root``) and used; after training, the model is evaluated
on its test split beside the shipped model (``--versus``, docs/models.md) and FPFH + RANSAC on the same pairs.

Outputs in ``--workdir``: metrics.jsonl, curves.png, config.json, checkpoints/{latest,best}/<step>/,
and (synthetic runs) eval.json.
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
    kill_hook,
    lazy,
    looks_like_3dmatch,
    nonneg_int,
    shout,
    start_distributed,
)
from gmonet_jax.common import quiet
from gmonet_jax.pretrained import shipped_path

checkpoints, distributed = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.distributed")
training, versus = lazy("gmonet_jax.train"), lazy("gmonet_jax.versus")
sources, synthetic = lazy("gmonet_jax.data.sources"), lazy("gmonet_jax.data.synthetic")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train_3dmatch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", type=Path, help="3DMatch root (GeoTransformer layout); default: synthetic data")
    p.add_argument("--preset", default=None,
                   help="3dmatch | cpu_demo | indoor_cpu (the long CPU schedule on the big synthetic world, "
                        "docs/training.md) | test (default: 3dmatch with --data-root, cpu_demo otherwise)")
    p.add_argument("--init-from", type=Path, default=None, metavar="PARAMS.npz",
                   help="fine-tune from these parameters: an export_numpy / import_geotransformer .npz; its stored "
                        "config is the run's config (--set still applies; --preset not allowed)")
    p.add_argument("--init-step", default=None, metavar="N|export",
                   help="with --init-from: a warm start that continues the schedule at step N (data order, "
                        "rotation curriculum, learning rate, loss warm-ups; the optimizer's moments start afresh), "
                        "e.g. to go on from the weights a lost run exported; 'export': the step the export records")
    p.add_argument("--val-pairs", type=nonneg_int, default=None,
                   help="validate on N pairs each epoch (= --set train.val_pairs=N; cpu_demo: 16, else all)")
    p.add_argument("--val-rr-pairs", type=nonneg_int, default=16,
                   help="also register N validation pairs each epoch and report their recall (RANSAC, "
                        "the smallest sample count of the preset; default 16, 0 to skip)")
    p.add_argument("--eval-pairs", type=nonneg_int, default=50,
                   help="synthetic runs: evaluate on N test pairs per benchmark (default 50; 0: all)")
    p.add_argument("--versus", default="indoor", metavar="NAME",
                   help="synthetic runs: evaluate this shipped model (docs/models.md) on the same test pairs "
                        "beside the run's model and FPFH, to show what training longer buys (default: indoor; "
                        "none: skip)")
    add_training_args(p, "train_3dmatch", cache_what="dataset", train_pairs_note="; cpu_demo: 150")
    return p


def select_sources(args, log=print, world: str = "default"):
    """(train_source, val_source, synthetic_root or None, default preset); ``world``: the synthetic dataset
    (``data.synthetic_world``) used when no real data is given."""
    if args.pairs is not None:
        if not args.pairs.is_dir():
            raise SystemExit(f"--pairs {args.pairs}: folder not found")
        src = sources.NpzPairSource(args.pairs)
        if len(src) == 0:
            raise SystemExit(f"--pairs {args.pairs}: no pair files")
        return src, src, None, "3dmatch"
    if args.data_root is not None:
        if not looks_like_3dmatch(args.data_root):
            raise SystemExit(f"--data-root {args.data_root}: not a 3DMatch root.\n{sources.THREEDMATCH_LAYOUT}")
        train = sources.ThreeDMatchSource(args.data_root, "train")
        if len(train) == 0:
            raise SystemExit(f"--data-root {args.data_root}: metadata/train.pkl lists no training pairs")
        return train, sources.ThreeDMatchSource(args.data_root, "val"), None, "3dmatch"
    shout(["No 3DMatch dataset given (--data-root): training on the SYNTHETIC indoor dataset",
           "(procedural rooms scanned by a virtual depth camera; numbers are not 3DMatch numbers).",
           "For the real benchmark: download 3DMatch in the GeoTransformer layout and pass",
           "  --data-root DIR   (DIR/data/train/<scene>/cloud_bin_N.pth, DIR/metadata/train.pkl, ...)"], log)
    root = synthetic.ensure_default_dataset(args.synthetic_root, progress=not args.no_progress,
                                            config=synthetic.WORLDS[world], workers=max(1, args.workers))
    log(f"[data] synthetic dataset: {root}")
    return sources.ThreeDMatchSource(root, "train"), sources.ThreeDMatchSource(root, "val"), root, "cpu_demo"


def warm_start_step(value: str | None, export) -> int:
    """``--init-step``'s step: N, or 'export' for the step the export records (0 without --init-step)."""
    if value is None:
        return 0
    if value == "export":
        step = checkpoints.export_meta(export).get("step")
        if not isinstance(step, int) or isinstance(step, bool) or step < 0:
            raise SystemExit(f"--init-step export: {export} records no step (not written by export_numpy from a "
                             "training run); give the step as a number")
        return step
    try:
        step = int(value)
    except ValueError:
        step = -1
    if step < 0:
        raise SystemExit(f"--init-step {value!r}: a step number >= 0 or 'export'")
    return step


def default_preset(args) -> str:
    """The preset a run gets without --preset: the paper's with real data, the CPU demo on synthetic data."""
    return "3dmatch" if (args.pairs is not None or args.data_root is not None) else "cpu_demo"


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    code = start_distributed(args, "experiments.train_3dmatch", argv)
    if code is not None:
        return code
    primary = distributed.is_primary()
    # every option is parsed and checked before any work (data generation, loading, compiling)
    init_params, init_step = None, 0
    if args.init_step is not None and args.init_from is None:
        raise SystemExit("--init-step needs --init-from (the weights exported at that step)")
    if args.init_from is not None:
        if args.preset is not None:
            raise SystemExit("--init-from uses the config stored in the export; drop --preset (use --set to change it)")
        init_params, stored = checkpoints.load_numpy(args.init_from)
        cfg = build_config("checkpoint", args.overrides, args.epochs, extra_presets={"checkpoint": lambda: stored})
        init_step = warm_start_step(args.init_step, args.init_from)
    else:
        cfg = build_config(args.preset or default_preset(args), args.overrides, args.epochs)
    if args.max_train_pairs is not None:
        cfg = cfg.replace(train=cfg.train.replace(train_pairs=args.max_train_pairs))
    if args.val_pairs is not None:
        cfg = cfg.replace(train=cfg.train.replace(val_pairs=args.val_pairs))
    check_workdir(args)
    others = {}
    if args.versus != "none" and args.data_root is None and args.pairs is None and not args.no_eval:
        others[args.versus] = checkpoints.load_numpy(shipped_path(args.versus))
    train_src, val_src, syn_root, _ = first_on_primary(  # process 0 writes the synthetic data
        lambda: select_sources(args, log=print if primary else quiet, world=cfg.data.synthetic_world))
    n_train = min(len(train_src), cfg.train.train_pairs or len(train_src))
    n_val = min(len(val_src), cfg.train.val_pairs or len(val_src))
    if primary:
        print(f"[train] preset {cfg.name}: {n_train} of {len(train_src)} training pairs, {n_val} validation pairs, "
              f"{cfg.train.epochs} epochs, workdir {args.workdir}"
              + (f", {distributed.process_count()} processes" if distributed.process_count() > 1 else ""))
    on_step = kill_hook(args, distributed.process_index())

    try:
        options = training.RunOptions(
            resume=args.resume, max_steps=args.max_steps, num_workers=args.workers, val_rr_pairs=args.val_rr_pairs,
            progress=not args.no_progress, on_step=on_step, overwrite=args.overwrite, init_params=init_params,
            init_step=init_step)
        summary = training.train_and_evaluate(cfg, args.workdir, training.TrainData(train_src, val_src), options)
    except training.TrainingStopped as e:
        print(f"[train] stopped: {e}", file=sys.stderr)
        return 2
    if syn_root is not None and not args.no_eval:
        params, _, _ = checkpoints.load_checkpoint_params(args.workdir)
        ladder = tuple(tuple(c) for c in summary["ladder"])  # the training shapes: no new compiles
        summary["eval"] = versus.versus_fpfh_3dmatch(params, cfg, syn_root, args.eval_pairs or None,
                                                     progress=not args.no_progress and primary, ladder=ladder,
                                                     log=print if primary else quiet, others=others)
        if primary:
            (args.workdir / "eval.json").write_text(json.dumps(summary["eval"], indent=1))
    if primary:
        (args.workdir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
