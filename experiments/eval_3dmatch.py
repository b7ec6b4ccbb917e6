"""Evaluate registration on 3DMatch / 3DLoMatch with the "N sampled points" protocol (paper Table I).

Examples::

    python -m experiments.eval_3dmatch --features fpfh --pairs ../shared/data/3dmatch --benchmark 3DMatch \
        --seeds 0,1,2 --json fpfh_3dmatch.json
    python -m experiments.eval_3dmatch --checkpoint runs/3dmatch --data-root data/3DMatch --benchmark 3DLoMatch

Features come from a *provider*: ``fpfh`` (Open3D FPFH, unit scores) or the network (``--checkpoint``), built by a
factory ``make(params, cfg) -> describe_fn`` named with ``--provider MODULE:FUNC`` (default
:data:`DEFAULT_MODEL_PROVIDER`); ``describe_fn(PairSample) -> Description`` (see
``gmonet_jax/registration/evaluate.py``). Both go through the same sampling / matching / RANSAC / metrics path.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
from pathlib import Path

from experiments.common import (
    add_distributed_args,
    add_verbose_arg,
    check_checkpoint_arg,
    check_output_dir,
    check_output_file,
    command,
    json_ready,
    lazy,
    nonneg_int,
    nonneg_int_list,
    positive_float,
    positive_int,
    positive_int_list,
    probability,
    start_distributed,
    write_json,
)
from gmonet_jax.arguments import ESTIMATOR_NAMES
from gmonet_jax.config import Config, apply_override, config_differences, get_config, validate_config
from gmonet_jax.paths import shared_data_dir

checkpoints, distributed = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.distributed")
sources = lazy("gmonet_jax.data.sources")
registration = lazy("gmonet_jax.registration")


DEFAULT_MODEL_PROVIDER = "gmonet_jax.inference:make_describer"


def default_gt_info_root() -> Path | None:
    d = shared_data_dir()
    root = d / "3dmatch" / "metadata" / "benchmarks" if d is not None else None
    return root if root is not None and root.is_dir() else None


def add_feature_args(p: argparse.ArgumentParser, *, voxel_default: float, checkpoint_note: str) -> None:
    """The "features" group shared by eval_3dmatch and eval_kitti: --features, --checkpoint, --provider,
    --fpfh-voxel, --fpfh-normals."""
    feat = p.add_argument_group("features")
    feat.add_argument("--features", choices=["fpfh", "model"], default=None,
                      help="fpfh: Open3D FPFH baseline; model: the network (needs --checkpoint). "
                           "Default: model when --checkpoint is given, else fpfh")
    feat.add_argument("--checkpoint", type=Path, help="orbax checkpoint (workdir / manager / step folder), a "
                      f".npz params export or a shipped model's name (indoor); {checkpoint_note}")
    feat.add_argument("--provider", default=DEFAULT_MODEL_PROVIDER,
                      help="MODULE:FUNC of the model feature-provider factory (params, cfg) -> describe_fn "
                           f"(default {DEFAULT_MODEL_PROVIDER})")
    feat.add_argument("--fpfh-voxel", type=positive_float, default=voxel_default,
                      help=f"FPFH voxel in metres (normals within 2x, features within 5x; default {voxel_default})")
    feat.add_argument("--fpfh-normals", choices=("stock", "centroid"), default="stock",
                      help="sign of FPFH's normals: stock (Open3D's, frame-dependent: the standard baseline) or "
                           "centroid (towards each cloud's centroid: rotation-equivariant; see --rotate)")


def add_ransac_args(proto, *, samples_default: str) -> None:
    """Sampling / RANSAC options shared by the evaluation commands (None = the preset's value)."""
    proto.add_argument("--samples", type=positive_int_list, default=None,
                       help=f"comma-separated sample counts per cloud (default: the preset's, {samples_default})")
    proto.add_argument("--seeds", type=nonneg_int_list, default=(0,),
                       help="comma-separated seeds; each changes sampling and RANSAC (default 0)")
    proto.add_argument("--ransac-iterations", type=positive_int, default=None,
                       help="RANSAC max iterations (default 50000)")
    proto.add_argument("--ransac-confidence", type=probability, default=None,
                       help="RANSAC confidence for early stopping (Open3D >= 0.12 meaning; default 0.999)")
    proto.add_argument("--mutual", action="store_true", help="keep only mutual nearest-neighbour matches")
    proto.add_argument("--estimator", choices=ESTIMATOR_NAMES, default=None,
                       help="ransac: the paper's protocol (N sampled points, Open3D RANSAC; the default); lgr: "
                            "local-to-global registration on the device, no sampling, reported once under 'all' "
                            "(needs --checkpoint; eval.lgr_* settings: eval.lgr_grouping=consistency groups "
                            "length-consistent fine matches, =patches uses one group per superpoint match, =reference "
                            "is the reference's own fine matching, the default of imported GeoTransformer weights)")
    proto.add_argument("--set", dest="overrides", action="append", default=[], metavar="eval.FIELD=VALUE",
                       help="override an evaluation setting of the preset, e.g. --set eval.lgr_seeds=512 "
                            "--set eval.lgr_grouping=patches (repeatable; parsed to the field's type and checked)")


def protocol_settings(args, cfg, features: str):
    """The preset's EvalConfig with the command's sampling / RANSAC / estimator options and ``--set eval.*``
    overrides applied and checked (SystemExit naming the option on a bad one)."""
    ev = cfg.eval
    for name in ("samples", "ransac_distance", "ransac_n", "ransac_iterations", "ransac_confidence", "estimator"):
        if getattr(args, name, None) is not None:
            ev = ev.replace(**{name: getattr(args, name)})
    if args.mutual:
        ev = ev.replace(mutual=True)
    for item in args.overrides:
        if not item.startswith("eval."):
            raise SystemExit(f"--set {item}: only eval.* settings can be changed here (the model's come from the "
                             "checkpoint)")
        try:
            ev = validate_config(apply_override(cfg.replace(eval=ev), item), source=f"--set {item}").eval
        except ValueError as e:
            raise SystemExit(f"--set {item}: {e}") from None
    from gmonet_jax.registration.estimators import ESTIMATORS

    if ESTIMATORS[ev.estimator].needs_network and features != "model":
        raise SystemExit(f"--estimator {ev.estimator} needs the network (--checkpoint CKPT): it runs on the "
                         "network's outputs")
    return ev


def add_output_args(p: argparse.ArgumentParser, est_log: bool = False) -> None:
    out = p.add_argument_group("output")
    out.add_argument("--json", type=Path, help="write the results JSON here (with every pair's estimated transform)")
    if est_log:
        out.add_argument("--est-log", type=Path, metavar="DIR",
                         help="write DIR/<scene>/est.log (the format of gt.log) with the estimated transforms of the "
                              "largest sample count and the first seed, for the official evaluation scripts")
    out.add_argument("--no-progress", action="store_true", help="hide progress bars")
    add_verbose_arg(p)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.eval_3dmatch", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("data (one of --pairs / --data-root)")
    src.add_argument("--pairs", type=Path, help="folder of <scene>__<ref_id>__<src_id>.npz pair files "
                     "(e.g. ../shared/data/3dmatch); pairs are filtered by their 'benchmark' field")
    src.add_argument("--data-root", type=Path, help="3DMatch root in the GeoTransformer layout "
                     "(data/test/<scene>/cloud_bin_N.pth + metadata/<benchmark>.pkl)")
    src.add_argument("--benchmark", default="3DMatch", choices=["3DMatch", "3DLoMatch"],
                     help="which benchmark's pairs and gt.info files to use (default 3DMatch)")
    src.add_argument("--limit", type=positive_int, default=None, help="evaluate only the first N pairs (smoke runs)")
    src.add_argument("--rotate", type=nonneg_int, default=None, metavar="SEED",
                     help="'rotated 3DMatch': turn every source fragment by a random rotation drawn from SEED "
                          "(uniform on SO(3), about its centroid) and judge each pair by the correspondence RMSE "
                          "< 0.2 m (gt.info belongs to the unturned fragments); shows whether a method holds when "
                          "the two scans come in arbitrary frames")
    add_feature_args(p, voxel_default=0.025, checkpoint_note="its stored config is the model's; with --preset "
                     "it must match that preset")
    proto = p.add_argument_group("protocol")
    proto.add_argument("--preset", default=None, help="config preset giving the RANSAC / metric settings and the "
                       "model a --checkpoint must match (3dmatch, kitti, cpu_demo, test, geotransformer_3dmatch, "
                       "geotransformer_kitti). Default: the checkpoint's own stored config for the model and the "
                       "3dmatch protocol (RANSAC, metrics); 3dmatch without a checkpoint. 'checkpoint': the "
                       "checkpoint's stored config for both")
    add_ransac_args(proto, samples_default="5000,2500,1000,500,250")
    proto.add_argument("--gt-info-root", type=Path, default=None,
                       help="folder holding <benchmark>/<scene>/gt.info (default: <data-root>/metadata/benchmarks "
                            "with --data-root, else ../shared/data/3dmatch/metadata/benchmarks when it exists)")
    proto.add_argument("--missing-gt-info", choices=["error", "rmse"], default="error",
                       help="a pair without a gt.info entry: 'error' stops naming the pair and file; 'rmse' "
                            "judges it by the correspondence RMSE (< 0.2 m) over its GT-overlapping points and "
                            "lists it in the output (use for synthetic pairs)")
    add_output_args(p, est_log=True)
    add_distributed_args(p)
    return p


# Data fields that change what the network sees (training-only fields such as point_limit or augmentation may
# legitimately differ between the training run and the evaluation preset).
NETWORK_DATA_FIELDS = ("voxel_size", "num_stages", "base_radius", "neighbor_limits", "fine_level")
# Model fields that belong to the weights, not to the preset (imported kernel points).
WEIGHT_FIELDS = ("kernel_points",)
#: ``--preset checkpoint``: take the model, data and protocol settings stored in the checkpoint itself
CHECKPOINT_PRESET = "checkpoint"


def config_mismatches(ckpt: Config, preset: Config) -> list[str]:
    """``section.field: checkpoint vs preset`` for every differing model field and network-relevant data field."""
    return [f"{sec}.{name}: checkpoint {va!r} vs preset {vb!r}"
            for sec, name, va, vb in config_differences(ckpt, preset)
            if (sec == "model" and name not in WEIGHT_FIELDS) or (sec == "data" and name in NETWORK_DATA_FIELDS)]


def protocol_eval(ckpt: Config, protocol: str):
    """The ``protocol`` preset's evaluation settings for a checkpoint's model; an imported GeoTransformer model
    (layout "geotransformer") keeps its own ``lgr_*`` settings: the reference's estimator belongs to its layout."""
    ev = get_config(protocol).eval
    if ckpt.model.layout != "geotransformer":
        return ev
    return ev.replace(**{f.name: getattr(ckpt.eval, f.name) for f in dataclasses.fields(ev)
                         if f.name.startswith("lgr_")})


def resolve_preset(name: str | None, checkpoint: Path | None, protocol: str = "3dmatch"):
    """(config, whether a checkpoint must match it, the loaded checkpoint (params, config) or None).

    ``name``: a named preset; ``checkpoint`` = the checkpoint's own stored config (an imported GeoTransformer
    model of any width, say); None = the checkpoint's config with the ``protocol`` preset's evaluation settings
    (the benchmark's RANSAC and metrics), or ``protocol`` itself without a checkpoint. The checkpoint is read
    once here and handed on to :func:`model_describer`."""
    if name is None and checkpoint is None:
        return get_config(protocol), True, None
    if name is None or name == CHECKPOINT_PRESET:
        if checkpoint is None:
            raise SystemExit("--preset checkpoint needs --checkpoint CKPT")
        check_checkpoint_arg(checkpoint)
        loaded = checkpoints.load_params(checkpoint)
        cfg = loaded[1] if name is not None else loaded[1].replace(eval=protocol_eval(loaded[1], protocol))
        return cfg, False, loaded
    try:
        return get_config(name), True, None
    except ValueError as e:
        raise SystemExit(f"--preset: {e}") from None


def load_provider_factory(spec: str):
    mod_name, _, func = spec.partition(":")
    if not mod_name or not func:
        raise SystemExit(f"--provider must be MODULE:FUNC, got {spec!r}")
    try:
        return getattr(importlib.import_module(mod_name), func)
    except (ImportError, AttributeError) as e:
        raise SystemExit(
            f"the model feature provider {spec!r} is not available ({type(e).__name__}: {e}). It must be a "
            "factory (params, cfg) -> describe_fn(PairSample) -> Description; pass another with --provider, "
            "or run the baseline with --features fpfh") from None


def model_describer(checkpoint: Path, cfg: Config | None, provider: str, loaded=None):
    """Load a checkpoint (or take ``loaded`` = its (params, config), already read), check its config against the
    preset (None: no check), and build the network's describe_fn."""
    if loaded is None:
        check_checkpoint_arg(checkpoint)
        loaded = checkpoints.load_params(checkpoint)
    params, ckpt_cfg = loaded
    diffs = config_mismatches(ckpt_cfg, cfg) if cfg is not None else []
    if diffs:
        raise SystemExit(f"--checkpoint {checkpoint} does not match --preset {cfg.name}:\n  " + "\n  ".join(diffs))
    return load_provider_factory(provider)(params, ckpt_cfg)


def load_pairs(args):
    """The pair source named on the command line (pairs are read one at a time during the evaluation)."""
    if (args.pairs is None) == (args.data_root is None):
        raise SystemExit("give exactly one of --pairs DIR or --data-root DIR")
    if args.pairs is not None:
        source = sources.NpzPairSource(args.pairs, benchmark=args.benchmark)
    else:
        source = sources.ThreeDMatchSource(args.data_root, split="test", benchmark=args.benchmark)
    n = len(source) if args.limit is None else min(args.limit, len(source))
    if n == 0:
        raise SystemExit(f"no {args.benchmark} pairs found in {args.pairs or args.data_root}")
    pairs = sources.SubsetSource(source, range(n))
    return pairs if getattr(args, "rotate", None) is None else sources.RotatedSource(pairs, seed=args.rotate)


@command
def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    check_output_file(args.json, "--json")  # before the evaluation, not after it
    if args.est_log is not None:
        check_output_dir(args.est_log, "--est-log")
        if args.rotate is not None:
            raise SystemExit("--est-log writes the official benchmark's files, which hold the unturned fragments' "
                             "transforms: drop --rotate or --est-log")
    primary = joined_run(args, "experiments.eval_3dmatch", argv)
    cfg, check, loaded = resolve_preset(args.preset, args.checkpoint)
    features = args.features or ("model" if args.checkpoint is not None else "fpfh")
    ev = protocol_settings(args, cfg, features)
    if features == "model":
        if args.checkpoint is None:
            raise SystemExit("--features model needs --checkpoint CKPT (or use --features fpfh)")
        describe = model_describer(args.checkpoint, cfg if check else None, args.provider, loaded)
    else:
        if args.checkpoint is not None:
            print("note: --features fpfh ignores --checkpoint", file=sys.stderr)
        describe = registration.FPFHDescriber(args.fpfh_voxel, normals=args.fpfh_normals)
    gt_root = args.gt_info_root
    if gt_root is None and args.data_root is not None and (args.data_root / "metadata" / "benchmarks").is_dir():
        gt_root = args.data_root / "metadata" / "benchmarks"
    if gt_root is None:
        gt_root = default_gt_info_root()
    if gt_root is None:
        print("note: no --gt-info-root and ../shared/data/3dmatch/metadata/benchmarks is absent", file=sys.stderr)
    elif not gt_root.is_dir():
        raise SystemExit(f"--gt-info-root {gt_root}: not a folder")
    try:
        pairs = load_pairs(args)
        if args.est_log is not None:
            check_est_log_scenes(args.est_log, pairs)
        report = registration.evaluate(pairs, describe, ev, benchmark=args.benchmark,
                                       gt_info=registration.GtInfoLookup(gt_root), seeds=args.seeds,
                                       on_missing_info=args.missing_gt_info, features_name=features,
                                       progress=not args.no_progress and primary)
    except (registration.GtInfoMissingError, FileNotFoundError, ValueError) as e:  # bad files / pairs: one clear line
        raise SystemExit(f"error: {e}") from None
    result = report.to_json()
    result["rotate_seed"] = args.rotate  # None: the fragments as they are
    if not primary:  # the pairs were split over the processes; process 0 reports and writes
        return result
    print(report.table())
    if args.rotate is not None:
        print(f"rotated pairs (--rotate {args.rotate}): every source turned by a random rotation, every pair judged "
              "by correspondence RMSE < 0.2 m")
    if report.missing_info:
        print(f"{len(report.missing_info)} pair(s) had no gt.info entry and were judged by correspondence RMSE:",
              *report.missing_info, sep="\n  ")
    if args.json is not None:  # first: it holds every pair's transform, the est.log files too
        write_json(args.json, json_ready(result), indent=2)
    if args.est_log is not None:
        fragments = _fragment_counts(gt_root, args.benchmark) if gt_root is not None else None
        files = report.write_est_logs(args.est_log, max(report.samples), report.seeds[0], fragments)
        print(f"wrote {len(files)} est.log file(s) under {args.est_log}")
    return result


def joined_run(args, module: str, argv) -> bool:
    """Join the multi-process runtime as the options say; True on the process that reports (process 0). With
    ``--local-processes N`` this process only launches the N copies and exits with their status (SystemExit)."""
    code = start_distributed(args, module, argv)
    if code is not None:
        raise SystemExit(code)
    return distributed.is_primary()


def check_est_log_scenes(folder: Path, pairs) -> None:
    """Fail before the evaluation when a scene's est.log folder under ``--est-log`` cannot be made (a file of
    that name is in the way)."""
    describe = getattr(pairs, "describe", None)
    for k in range(len(pairs)):
        meta = describe(k) if callable(describe) else pairs[k].meta
        target = Path(folder) / (str(meta.get("scene") or "unknown"))
        if target.exists() and not target.is_dir():
            raise SystemExit(f"--est-log {folder}: {target} is a file, not a folder for {target.name}/est.log")


def _fragment_counts(gt_root: Path, benchmark: str) -> dict[str, int]:
    """{scene: fragment count} from the gt.log headers under ``gt_root/benchmark`` (empty when absent)."""
    out = {}
    folder = Path(gt_root) / benchmark
    if folder.is_dir():
        for d in folder.iterdir():
            if (d / "gt.log").is_file():
                out[d.name] = sources.read_gt_log(d / "gt.log")[1]
    return out


if __name__ == "__main__":
    main()
