"""Time the PyTorch reference (qinzheng93/GeoTransformer, 3DMatch model, released width) on this CPU.

    ~/refenv/bin/python -m experiments.bench_reference --geotransformer ~/ref/GeoTransformer
        [--inputs PATH/inputs.npz] [--repeats 3] [--threads 2] [--loss features|reference] [--seed 7351]
        [--json OUT.json]

Run it from the repository root, under a separate virtual environment with torch (not this project's): it imports
the standard library, numpy, torch and the reference's own code only - never JAX or gmonet_jax - so that its
numbers can stand beside ``python -m experiments.bench_model``'s (same pair, same keys) in one table.

What it measures, on the reference pyramid of the real pair 7-scenes-redkitchen 0-1 (``inputs.npz`` of
``../shared/reference/geotransformer_3dmatch_small``, stack mode, 4 levels; README there) - the reference's own
collate output, so no grid subsampling or radius search runs here:

* the model: ``create_model(make_cfg())`` of the experiment folder
  ``experiments/geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn`` of the checkout, at its released
  width (backbone init_dim 64 / output_dim 256 / group_norm 32, transformer 1024 -> 256, 4 heads; ~9.83 M
  parameters), random initialisation (``torch.manual_seed`` / ``np.random.seed`` of ``--seed``), float32, CPU,
  ``torch.set_num_threads(--threads)``;
* ``forward_s``: ``model(data_dict)`` in eval mode under ``torch.no_grad()`` - ground-truth patch overlaps, KPConv
  backbone (encoder + decoder to level 1), geometric transformer, coarse matching, 100 Sinkhorn iterations on
  256 patch pairs, local-to-global registration; ``backbone_s`` / ``transformer_s``: ``model.backbone`` and
  ``model.transformer`` alone on the same input (eval, no_grad); ``other_s`` = forward - backbone - transformer
  (mostly the Sinkhorn layer: 100 iterations of logsumexp over 256 x 65 x 65, ~400 calls);
* ``train_step_s``: train mode, forward, a loss, ``backward()``, ``torch.optim.Adam(lr=1e-4).step()``. ``--loss
  features`` (default): the sum of squares of ``ref_feats_c``, ``src_feats_c``, ``ref_feats_f``, ``src_feats_f``
  (gradients reach the backbone and the transformer, not the optimal-transport head); ``--loss reference``: the
  experiment's ``OverallLoss`` (coarse weighted circle loss + fine matching loss through the Sinkhorn layer).
  In train mode the model draws its 128 coarse targets from the ground truth it computes from ``transform``
  (with numpy's random generator); nothing else is needed from the data;
* every time is the median over ``--repeats`` after one warm-up call (wall clock; ``*_cpu_s``: process CPU
  time, which shows how far a busy machine inflated the wall clock); ``peak_rss_gb``: ``ru_maxrss`` of the whole
  process (KiB / 1e6, as bench_model), after all timings; ``peak_rss_after_forward_gb``: before the train step.

Two adaptations, neither of which touches the arithmetic: the reference's C++ extension (``geotransformer.ext``:
grid subsampling and radius search, used only by its data preprocessing) is not compiled - a stub module stands
in ``sys.modules`` and raises if anything calls it; and the reference calls ``.cuda()`` on tensors it creates
inside the forward, so ``torch.Tensor.cuda`` is made the identity (everything stays on the CPU). Importing the
experiment's ``config.py`` creates ``output/<experiment>/...`` folders inside the checkout (its own side effect).

Setup - the commands this harness was first run with (torch 2.13 CPU, python 3.11; elsewhere take torch from
PyPI or ``--index-url https://download.pytorch.org/whl/cpu`` instead of the local wheel):

    python3.11 -m venv ~/refenv
    ~/refenv/bin/pip install /opt/wheels/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl numpy
    ~/refenv/bin/pip install easydict einops ipdb scipy matplotlib open3d   # what the reference's modules import
    #   (pyproject.toml's optional group reference-bench lists this set; install the packages, not this project)
    mkdir -p ~/ref/GeoTransformer
    git --git-dir=<bare mirror> archive HEAD ':(exclude)data' | tar -x -C ~/ref/GeoTransformer
    #   (a mirror of github.com/qinzheng93/GeoTransformer, or: git clone <that URL> ~/ref/GeoTransformer; commit
    #   e7a135a, the one the shared reference fixtures come from; its data/ folder, dataset metadata, is not needed)

Prints a table; ``--json`` writes every number above plus points per level, parameter count, torch version,
threads and the load average before and after.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import statistics
import sys
import time
import types
from pathlib import Path

EXPERIMENT = "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn"
FIXTURE = Path("reference") / "geotransformer_3dmatch_small" / "inputs.npz"
LEVEL_KEYS = ("points", "lengths", "neighbors", "subsampling", "upsampling")


def default_inputs() -> Path:
    """``inputs.npz`` of the shared 3DMatch reference fixture: beside ``$GMONET_SHARED_DATA`` or in
    ``<repo>/../shared`` (the rule of gmonet_jax.paths, without importing it)."""
    env = os.environ.get("GMONET_SHARED_DATA")
    roots = [Path(env).parent] if env else []
    roots.append(Path(__file__).resolve().parents[1].parent / "shared")
    for root in roots:
        if (root / FIXTURE).is_file():
            return root / FIXTURE
    return roots[-1] / FIXTURE


def check_checkout(root: Path) -> Path:
    """The experiment folder of the checkout ``root``; SystemExit naming the path when it is not one."""
    exp = root / "experiments" / EXPERIMENT
    if not root.is_dir():
        raise SystemExit(f"bench_reference: --geotransformer {root}: no such directory (a checkout of "
                         "qinzheng93/GeoTransformer; see this module's docstring)")
    for need in (root / "geotransformer" / "__init__.py", exp / "config.py", exp / "model.py"):
        if not need.is_file():
            raise SystemExit(f"bench_reference: --geotransformer {root}: not a GeoTransformer checkout "
                             f"({need} is missing)")
    return exp


def import_torch():
    try:
        import torch
    except ImportError as e:
        raise SystemExit(f"bench_reference: torch is not importable by {sys.executable} ({e}); run this under "
                         "the reference environment (~/refenv, see the docstring)") from None
    return torch


def install_ext_stub() -> types.ModuleType:
    """Puts a stand-in for the reference's C++ extension into ``sys.modules``; calling anything in it raises."""

    def refuse(name: str):
        def call(*args, **kwargs):
            raise RuntimeError(f"geotransformer.ext.{name} was called: bench_reference does not build the "
                               "reference's C++ extension (data preprocessing); the pyramid comes precomputed")

        return call

    stub = types.ModuleType("geotransformer.ext", "stand-in for the uncompiled C++ extension (bench_reference)")
    stub.grid_subsampling = refuse("grid_subsampling")
    stub.radius_neighbors = refuse("radius_neighbors")

    def __getattr__(name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return refuse(name)

    stub.__getattr__ = __getattr__
    sys.modules["geotransformer.ext"] = stub
    return stub


def load_by_path(name: str, path: Path) -> types.ModuleType:
    """Imports ``path`` as the top-level module ``name`` (as the reference's scripts see it: ``import model``)."""
    old = sys.modules.get(name)
    if old is not None and Path(getattr(old, "__file__", "") or "").resolve() != path.resolve():
        raise SystemExit(f"bench_reference: a module {name!r} from {old.__file__} is already loaded; cannot import "
                         f"{path} under that name")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def import_reference(root: Path, exp: Path, torch):
    """(config, model, loss) modules of the experiment, the checkout and its experiment folder put first on
    sys.path; the ext stub installed; ``Tensor.cuda`` the identity."""
    sys.path[:0] = [str(exp), str(root)]
    install_ext_stub()
    torch.Tensor.cuda = lambda self, *args, **kwargs: self  # the reference's .cuda() calls: stay on the CPU
    return (load_by_path("config", exp / "config.py"), load_by_path("model", exp / "model.py"),
            load_by_path("loss", exp / "loss.py"))


def build_model(config_mod, model_mod, seed: int, torch, np):
    """(model, cfg): the released-width 3DMatch model, randomly initialised from ``seed``."""
    torch.manual_seed(seed)
    np.random.seed(seed)  # KPConv's kernel-point rotation at construction; the train-mode target draw
    cfg = config_mod.make_cfg()
    return model_mod.create_model(cfg).float().eval(), cfg


def load_data_dict(path: Path, torch, np) -> dict:
    """The data_dict ``registration_collate_fn_stack_mode`` gives the model (batch 1), from the fixture's arrays:
    per-level lists of points / lengths / neighbors (and subsampling / upsampling between levels), all-ones
    features, the transform (src -> ref)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    levels = 0
    while f"points_{levels}" in arrays:
        levels += 1
    if levels < 2:
        raise SystemExit(f"bench_reference: {path}: no points_0, points_1, ... arrays (not the reference pyramid)")
    data = {k: [] for k in LEVEL_KEYS}
    for i in range(levels):
        for k in LEVEL_KEYS:
            if k in ("subsampling", "upsampling") and i == levels - 1:
                continue
            a = arrays[f"{k}_{i}"]
            data[k].append(torch.from_numpy(np.ascontiguousarray(a, np.float32 if k == "points" else np.int64)))
        if int(data["lengths"][i].sum()) != data["points"][i].shape[0]:
            raise SystemExit(f"bench_reference: {path}: lengths_{i} does not add up to the rows of points_{i}")
    data["features"] = torch.ones((data["points"][0].shape[0], 1), dtype=torch.float32)
    data["transform"] = torch.from_numpy(np.asarray(arrays["transform"], np.float32))
    data["batch_size"] = 1
    return data


def median_seconds(fn, repeats: int) -> tuple[float, float]:
    """(median wall s, median process CPU s) of ``fn()`` over ``repeats`` calls after one warm-up call."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # Linux: KiB (the convention of bench_model)


def features_loss(out: dict, data: dict):
    return sum((out[k] ** 2).sum() for k in ("ref_feats_c", "src_feats_c", "ref_feats_f", "src_feats_f"))


def forward_timings(model, data: dict, repeats: int, torch) -> dict:
    """(a) the forward in eval mode under no_grad, and its backbone and transformer parts alone."""
    res = {}
    with torch.no_grad():
        out = model(data)
        res["gt_node_corr"] = int(out["gt_node_corr_indices"].shape[0])
        res["fine_corr"] = int(out["ref_corr_points"].shape[0])
        del out
        res["forward_s"], res["forward_cpu_s"] = median_seconds(lambda: model(data), repeats)
        res["backbone_s"], res["backbone_cpu_s"] = median_seconds(
            lambda: model.backbone(data["features"], data), repeats)
        feats_c = model.backbone(data["features"], data)[-1]
        n_ref_c = int(data["lengths"][-1][0])
        pts_c = data["points"][-1]
        args = (pts_c[:n_ref_c][None], pts_c[n_ref_c:][None], feats_c[:n_ref_c][None], feats_c[n_ref_c:][None])
        res["transformer_s"], res["transformer_cpu_s"] = median_seconds(lambda: model.transformer(*args), repeats)
    res["other_s"] = res["forward_s"] - res["backbone_s"] - res["transformer_s"]
    return res


def run(root: Path, inputs: Path, repeats: int, threads: int, loss_kind: str = "features", seed: int = 7351) -> dict:
    exp = check_checkout(root)
    if not inputs.is_file():
        raise SystemExit(f"bench_reference: --inputs {inputs}: no such file (the reference pyramid, inputs.npz of "
                         "shared/reference/geotransformer_3dmatch_small)")
    torch = import_torch()
    import numpy as np

    load_before = os.getloadavg()
    torch.set_num_threads(threads)
    config_mod, model_mod, loss_mod = import_reference(root, exp, torch)
    model, cfg = build_model(config_mod, model_mod, seed, torch, np)
    data = load_data_dict(inputs, torch, np)
    n_levels = len(data["points"])
    if n_levels != cfg.backbone.num_stages:
        raise SystemExit(f"bench_reference: {inputs} has {n_levels} levels, the model {cfg.backbone.num_stages}")
    lengths = [[int(v) for v in le] for le in data["lengths"]]
    res = {
        "reference": str(root), "experiment": EXPERIMENT, "inputs": str(inputs), "torch": torch.__version__,
        "python": platform.python_version(), "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(), "cpu_count": os.cpu_count(), "repeats": repeats,
        "seed": seed, "loss": loss_kind, "param_count": sum(p.numel() for p in model.parameters()),
        "widths": {"backbone_init_dim": cfg.backbone.init_dim, "backbone_output_dim": cfg.backbone.output_dim,
                   "group_norm": cfg.backbone.group_norm, "transformer_input_dim": cfg.geotransformer.input_dim,
                   "transformer_hidden_dim": cfg.geotransformer.hidden_dim,
                   "transformer_output_dim": cfg.geotransformer.output_dim},
        "points_per_level": {"ref": [le[0] for le in lengths], "src": [le[1] for le in lengths]},
        "fine_level": 1,
    }

    res.update(forward_timings(model, data, repeats, torch))  # (a)
    res["peak_rss_after_forward_gb"] = peak_rss_gb()

    # (b) network train step: train mode, forward, loss, backward, Adam
    if loss_kind == "reference":
        criterion = loss_mod.OverallLoss(cfg)
        loss_fn = lambda out, data: criterion(out, data)["loss"]
    else:
        loss_fn = features_loss
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    losses = []

    def step():
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(data), data)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))

    res["train_step_s"], res["train_step_cpu_s"] = median_seconds(step, repeats)
    res["loss_first"], res["loss_last"] = losses[0], losses[-1]
    res["peak_rss_gb"] = peak_rss_gb()
    res["loadavg_before"], res["loadavg_after"] = list(load_before), list(os.getloadavg())
    return res


def print_table(res: dict) -> None:
    pts = res["points_per_level"]
    print(f"reference {res['reference']} ({res['experiment']})")
    print(f"torch {res['torch']}  threads {res['threads']} (interop {res['interop_threads']})  cpus {res['cpu_count']}"
          f"  repeats {res['repeats']}  loss {res['loss']}  params {res['param_count']:,}")
    print(f"points per level  ref {' / '.join(map(str, pts['ref']))}  src {' / '.join(map(str, pts['src']))}"
          f"  (fine level {res['fine_level']}; GT node corr {res['gt_node_corr']}, fine corr {res['fine_corr']})")
    print(f"load average before {res['loadavg_before'][0]:.2f}, after {res['loadavg_after'][0]:.2f}")
    print(f"{'metric':<26}{'wall s':>10}{'CPU s':>10}")
    for key in ("forward", "backbone", "transformer", "train_step"):
        print(f"{key + '_s':<26}{res[key + '_s']:>10.3f}{res[key + '_cpu_s']:>10.3f}")
    print(f"{'other_s (fwd - bb - tr)':<26}{res['other_s']:>10.3f}")
    print(f"{'peak_rss_gb':<26}{res['peak_rss_gb']:>10.2f}   (after forward {res['peak_rss_after_forward_gb']:.2f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_reference", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--geotransformer", type=Path, required=True, help="a checkout of qinzheng93/GeoTransformer")
    ap.add_argument("--inputs", type=Path, default=None,
                    help="the reference pyramid (default: shared/reference/geotransformer_3dmatch_small/inputs.npz)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per measurement, after one warm-up")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--loss", choices=("features", "reference"), default="features",
                    help="train-step loss: sum of squares of the coarse and fine features, or the reference's own")
    ap.add_argument("--seed", type=int, default=7351, help="torch / numpy seed of the random initialisation")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        ap.error("--repeats and --threads must be >= 1")
    root = args.geotransformer.expanduser()
    check_checkout(root)  # before torch is imported: a wrong path answers at once
    res = run(root, (args.inputs or default_inputs()).expanduser(), args.repeats, args.threads, args.loss, args.seed)
    print_table(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
