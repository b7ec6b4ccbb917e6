"""GeoTransformer (the PyTorch reference implementation) in our terms: its state_dict as our params, its stacked
pyramid as our ``Batch``, and its coarse matching.

* :func:`import_state_dict` - a GeoTransformer ``state_dict`` (``name -> array``, e.g. from
  :func:`gmonet_jax.torch_checkpoint.load_state_dict`) for the 3DMatch (4 stages) or KITTI (5 stages) model at any
  width -> ``(Config, params, ImportReport)``. The widths (init dim, encoder channels, transformer dims, block
  pattern, fine dim) and every KPConv layer's kernel points are read off the tensors; what shapes cannot tell
  (group-norm groups, heads, radii, sigmas) comes from the preset and is checked against the shapes. Every
  reference tensor is mapped or listed as unused with its reason; a state_dict of another layout is refused with
  a message naming the first tensor that does not fit.
* :func:`batch_from_stacked` - the reference's stack-mode pyramid (``points_i``, ``lengths_i``, ``neighbors_i``,
  ``subsampling_i``, ``upsampling_i``; indices into the stacked ref + src rows, shadow = the stacked count) ->
  our per-cloud padded ``Batch`` (labels left empty).
* :func:`coarse_matching` - the reference's eval-mode superpoint matching (dual-normalised
  ``exp(-|f_i - f_j|^2)``, top k).

Conventions differ in three places, all options of ``ModelConfig`` that the import sets:
``layout="geotransformer"`` (decoder from the backbone's coarse features, no overlap heads; for GMONet's layout the
decoder and overlap head are freshly initialised), ``conventions="reference"`` (KPConv's neighbour count and the
max-pool padding), ``kernel_points`` (the imported per-layer kernel points).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.config import Config, get_config, validate_config
from gmonet_jax.data.batch import Batch, PairSample
from gmonet_jax.data.labels import superpoint_patches
from gmonet_jax.data.loader import make_batch, repad_batch
from gmonet_jax.errors import InputError
from gmonet_jax.geometry import apply_transform
from gmonet_jax.model import attention, gmonet
from gmonet_jax.model.backbone import _stage_layers, layer_kernel_points, layer_names, reference_block_name
from gmonet_jax.registration.device import register_lgr
from gmonet_jax.registration.lgr import LGRConfig, coarse_matches, lgr, reference_patch_matching
from gmonet_jax.torch_checkpoint import load_state_dict

#: reference tensors that have no counterpart in our params, with the reason
UNUSED_REASONS = {
    "transformer.embedding.embedding.div_term": "constant buffer of the sinusoidal embedding (checked equal to ours)",
    "optimal_transport.alpha": "dustbin score of the reference's learnable optimal transport in fine matching "
                               "(not part of the feature network: carried as eval.lgr_ot_alpha)",
}
_CANCEL_SOFTMAX = "adds a constant to every attention score of a row; cancels in the softmax"
_CANCEL_GN = "per-channel bias before a GroupNorm with one channel per group; cancels in the normalisation"

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class ImportReport:
    """What the import did: ``mapped`` (reference name -> our path), ``unused`` (name -> reason), ``fresh`` (our
    paths initialised anew: GMONet's decoder and overlap head when importing into GMONet's layout), ``notes``."""

    mapped: dict[str, str] = dataclasses.field(default_factory=dict)
    unused: dict[str, str] = dataclasses.field(default_factory=dict)
    fresh: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        lines = [f"{len(self.mapped)} reference tensors mapped, {len(self.unused)} unused:"]
        lines += [f"  unused {k}: {v}" for k, v in sorted(self.unused.items())]
        if self.fresh:
            lines.append(f"freshly initialised (not in the reference): {', '.join(self.fresh)}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ config from shapes
def _stages(sd: Mapping[str, np.ndarray]) -> int:
    n = 1
    while f"backbone.encoder{n + 1}_1.KPConv.weights" in sd:
        n += 1
    return n


def _shape(sd, name: str, source: str) -> tuple[int, ...]:
    if name not in sd:
        raise InputError(f"{source}: missing tensor {name!r} (not a GeoTransformer state_dict of this layout)")
    return tuple(np.shape(sd[name]))


#: the names of GeoTransformer's tensors (backbone, decoder, transformer, matching); others are "unexpected"
_REFERENCE_NAMES = re.compile(
    r"backbone\.encoder\d+_\d+\.(KPConv\.(weights|bias|kernel_points)|(norm|norm_conv)\.norm\.(weight|bias)"
    r"|unary(1|2|_shortcut)\.(mlp|norm\.norm)\.(weight|bias))"
    r"|backbone\.decoder\d+\.(mlp|norm\.norm)\.(weight|bias)"
    r"|transformer\.(in_proj|out_proj|embedding\.proj_[da])\.(weight|bias)"
    r"|transformer\.transformer\.layers\.\d+\.(attention\.attention\.proj_[qkvp]|attention\.linear|attention\.norm"
    r"|output\.expand|output\.squeeze|output\.norm)\.(weight|bias)"
    r"|transformer\.embedding\.embedding\.div_term|optimal_transport\.alpha")


def _expected_rank(name: str) -> tuple[int, str] | None:
    """(rank, what) a GeoTransformer tensor of this name has; None for names the import does not know (refused
    later as unexpected)."""
    if not _REFERENCE_NAMES.fullmatch(name):
        return None
    parts = name.split(".")
    last, parent = parts[-1], (parts[-2] if len(parts) > 1 else "")
    if name.endswith(".KPConv.weights"):
        return 3, "KPConv weight (kernel points, in, out)"
    if name.endswith(".KPConv.kernel_points"):
        return 2, "kernel point array (kernel points, 3)"
    if name == "optimal_transport.alpha":
        return 0, "scalar"
    if name == "transformer.embedding.embedding.div_term":
        return 1, "vector of frequencies"
    if last == "bias" or (last == "weight" and "norm" in parent):
        return 1, "bias / normalisation weight (channels,)"
    return 2, "torch Linear weight (out, in)"  # the remaining names are Linear weights


def check_state_dict_shapes(sd: Mapping[str, Any], source: str = "state_dict") -> None:
    """Refuse, before the config is read off it, a state_dict that is no GeoTransformer one or holds a tensor of the
    wrong rank (:class:`InputError` naming the tensor, its shape and the expected rank). ``sd``: name -> array, or
    anything with a ``shape`` (the :class:`~gmonet_jax.torch_checkpoint.TensorInfo` of a file not yet read, so a
    foreign checkpoint is refused before its tensors are allocated)."""
    if "backbone.encoder1_1.KPConv.weights" not in sd:
        raise InputError(f"{source}: no tensor 'backbone.encoder1_1.KPConv.weights' - not a GeoTransformer "
                         "state_dict (its keys start with " + ", ".join(repr(k)[:80] for k in sorted(sd)[:3])
                         + " ...)")
    for name, value in sd.items():
        rule = _expected_rank(name)
        if rule is None:
            continue
        rank, what = rule
        shape = tuple(np.shape(value))
        if name == "optimal_transport.alpha" and math.prod(shape) == 1:
            continue  # a scalar saved as (1,) reads as well
        if len(shape) != rank:
            raise InputError(f"{source}: tensor {name!r} has shape {shape} (rank {len(shape)}); a GeoTransformer "
                             f"{what} has rank {rank}")
        if name.endswith(".KPConv.kernel_points") and shape[1] != 3:
            raise InputError(f"{source}: tensor {name!r} has shape {shape}; kernel points are (kernel points, 3)")


def config_from_state_dict(sd: Mapping[str, np.ndarray], preset: Config, *, layout: str = "geotransformer",
                           source: str = "state_dict") -> Config:
    """``preset`` with the model's widths, block pattern and kernel points read off ``sd``.

    The number of encoder stages must equal the preset's (3DMatch: 4, KITTI: 5): the error names the tensor. Every
    tensor read here is first checked for its rank (:func:`check_state_dict_shapes`)."""
    check_state_dict_shapes(sd, source)
    stages = _stages(sd)
    if stages != preset.model.num_stages:
        first = (f"backbone.encoder{stages}_1.KPConv.weights" if stages > preset.model.num_stages
                 else f"backbone.encoder{preset.model.num_stages}_1.KPConv.weights")
        raise InputError(f"{source}: tensor {first!r} says the backbone has {stages} stages, preset "
                         f"{preset.name!r} has {preset.model.num_stages} (3DMatch models have 4, KITTI models 5; "
                         "choose the matching --preset)")
    k, cin, init_dim = _shape(sd, "backbone.encoder1_1.KPConv.weights", source)
    channels = [_shape(sd, "backbone.encoder1_2.unary2.mlp.weight", source)[0]]
    channels += [_shape(sd, f"backbone.encoder{s}_3.unary2.mlp.weight", source)[0] for s in range(2, stages + 1)]
    hidden, t_in = _shape(sd, "transformer.in_proj.weight", source)
    out_dim = _shape(sd, "transformer.out_proj.weight", source)[0]
    blocks = []
    i = 0
    while f"transformer.transformer.layers.{i}.attention.attention.proj_q.weight" in sd:
        blocks.append("self" if f"transformer.transformer.layers.{i}.attention.attention.proj_p.weight" in sd
                      else "cross")
        i += 1
    if layout == "geotransformer":  # the reference's decoder: its last layer names the fine level and width
        decoders = sorted(int(k[len("backbone.decoder"):].split(".")[0]) for k in sd
                          if k.startswith("backbone.decoder") and k.endswith(".mlp.weight"))
        if not decoders:
            raise InputError(f"{source}: no tensor 'backbone.decoder<N>.mlp.weight' (the reference's decoder)")
        fine_level = decoders[0] - 1
        fine_dim = _shape(sd, f"backbone.decoder{decoders[0]}.mlp.weight", source)[0]
    else:  # GMONet's decoder is initialised afresh: the preset's fine level and width
        fine_level, fine_dim = preset.model.fine_level, preset.model.fine_dim
    model = preset.model.replace(fine_level=fine_level,
        num_stages=stages, input_dim=cin, init_dim=init_dim, kernel_size=k, encoder_channels=tuple(channels),
        transformer_input_dim=t_in, hidden_dim=hidden, output_dim=out_dim, blocks=tuple(blocks),
        fine_dim=fine_dim, layout=layout, conventions="reference",
        kernel_points=tuple(_kernel_points(sd, preset.model.replace(num_stages=stages), source)))
    cfg = preset.replace(data=preset.data.replace(fine_level=fine_level), model=model,
                         loss=preset.loss.replace(use_overlap=layout != "geotransformer"))
    for c in (init_dim, *channels, *[c // 4 for c in channels]):
        if c % model.group_norm:
            raise InputError(f"{source}: {c} channels are not divisible by the preset's group_norm = "
                             f"{model.group_norm} groups; give --set model.group_norm=N (the reference's config)")
    return validate_config(cfg, source=source)


def _kernel_points(sd, model, source) -> list[tuple]:

    out = []
    for name in layer_names(model):
        kp_name = f"backbone.{reference_block_name(name)}.KPConv.kernel_points"
        pts = np.asarray(sd[kp_name], np.float64) if kp_name in sd else None
        if pts is None or pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"{source}: missing or malformed kernel points {kp_name!r}")
        out.append(tuple(tuple(float(v) for v in row) for row in pts))
    return out


# ------------------------------------------------------------------------------------------ state_dict -> params
def _linear(ref: str, path: tuple) -> list[tuple[str, tuple, str]]:
    """A torch Linear ``ref`` (weight (out, in), bias) onto our linear at ``path`` (w (in, out), b)."""
    return [(f"{ref}.weight", path + ("w",), "T"), (f"{ref}.bias", path + ("b",), "")]


def _norm(ref: str, path: tuple) -> list[tuple[str, tuple, str]]:
    """A torch GroupNorm / LayerNorm ``ref`` (weight, bias) onto our norm at ``path`` (scale, bias)."""
    return [(f"{ref}.weight", path + ("scale",), ""), (f"{ref}.bias", path + ("bias",), "")]


def _mapping(cfg: Config) -> list[tuple[str, tuple, str]]:
    """(reference tensor, our path, how) for every parameter our model may take; ``how`` is "T" (torch Linear
    (out, in) -> (in, out)) or "" (as is). Entries for parameters our model omits are skipped by the caller."""

    m = cfg.model
    rows = []
    for name in layer_names(m):
        ref, enc = f"backbone.{reference_block_name(name)}", ("encoder", name)
        rows += [(f"{ref}.KPConv.weights", enc + ("kpconv", "w"), ""),
                 (f"{ref}.KPConv.bias", enc + ("kpconv", "b"), "")]
        rows += _norm(f"{ref}.{'norm' if name == 'conv0' else 'norm_conv'}.norm", enc + ("norm",))
        for ours, theirs in (("unary1", "unary1"), ("unary2", "unary2"), ("shortcut", "unary_shortcut")):
            rows += _linear(f"{ref}.{theirs}.mlp", enc + (ours, "linear")) + _norm(f"{ref}.{theirs}.norm.norm",
                                                                                   enc + (ours, "norm"))
    if m.layout == "geotransformer":
        for level in range(m.num_stages - 2, m.fine_level - 1, -1):
            ref, dec = f"backbone.decoder{level + 1}", ("decoder", f"dec{level}")
            rows += _linear(f"{ref}.mlp", dec + ("linear",)) + _norm(f"{ref}.norm.norm", dec + ("norm",))
    t = ("transformer",)
    rows += _linear("transformer.embedding.proj_d", t + ("embedding", "proj_d"))
    rows += _linear("transformer.embedding.proj_a", t + ("embedding", "proj_a"))
    rows += _linear("transformer.in_proj", t + ("in_proj",)) + _linear("transformer.out_proj", t + ("out_proj",))
    for i, _ in enumerate(m.blocks):
        ref, blk = f"transformer.transformer.layers.{i}", t + ("blocks", i)
        for ours, theirs in (("q", "attention.attention.proj_q"), ("k", "attention.attention.proj_k"),
                             ("v", "attention.attention.proj_v"), ("g", "attention.attention.proj_p"),
                             ("out", "attention.linear"), ("ff1", "output.expand"), ("ff2", "output.squeeze")):
            rows += _linear(f"{ref}.{theirs}", blk + (ours,))
        rows += _norm(f"{ref}.attention.norm", blk + ("norm1",)) + _norm(f"{ref}.output.norm", blk + ("norm2",))
    return rows


def _get(tree, path):
    for p in path:
        tree = tree[p]
    return tree


def _set(tree, path, value):
    for p in path[:-1]:
        tree = tree[p]
    tree[path[-1]] = value


def _why_unused(name: str, cfg: Config) -> str | None:
    if name in UNUSED_REASONS:
        return UNUSED_REASONS[name]
    if name.endswith(".KPConv.kernel_points"):
        return "kernel points: imported into model.kernel_points (fixed, not a parameter)"
    if name.startswith("backbone.decoder") and cfg.model.layout != "geotransformer":
        return "the reference's decoder (GMONet's layout decodes [transformer output | overlap]; freshly initialised)"
    if name.endswith(("proj_k.bias", "proj_p.bias")) or name in ("transformer.embedding.proj_d.bias",
                                                                 "transformer.embedding.proj_a.bias"):
        return _CANCEL_SOFTMAX
    if name.endswith((".KPConv.bias", ".mlp.bias")):
        return _CANCEL_GN
    return None


def import_state_dict(sd: Mapping[str, np.ndarray], preset: Config, *, layout: str = "geotransformer",
                      seed: int = 0, source: str = "state_dict") -> tuple[Config, dict, ImportReport]:
    """GeoTransformer ``state_dict`` -> (our Config, our params, report). See the module docstring."""

    sd = {k: np.asarray(v) for k, v in sd.items()}
    cfg = config_from_state_dict(sd, preset, layout=layout, source=source)
    # shapes only: every parameter is then either imported or (GMONet's layout) freshly initialised below, so the
    # op-by-op random initialisation of the whole network (~10 s on a CPU) runs only when a block is fresh
    shapes = jax.eval_shape(lambda: gmonet.init_params(jax.random.PRNGKey(seed), cfg.model))
    params = jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), shapes)
    expected = {tuple(_path_keys(p)): tuple(leaf.shape) for p, leaf in jax.tree_util.tree_flatten_with_path(params)[0]}
    report = ImportReport()
    done = set()
    for name, path, how in _mapping(cfg):
        if path not in expected:  # a parameter our model omits (a bias that cancels) or a block it has not
            continue
        if name not in sd:
            raise InputError(f"{source}: missing tensor {name!r} (our {'/'.join(map(str, path))} needs it)")
        value = sd[name].T if how == "T" else sd[name]
        if tuple(value.shape) != expected[path]:
            raise InputError(f"{source}: tensor {name!r} has shape {tuple(sd[name].shape)}, the model read off "
                             f"the other tensors needs {expected[path]}{' (transposed)' if how == 'T' else ''}")
        _set(params, path, np.ascontiguousarray(value, np.float32))
        report.mapped[name] = "/".join(map(str, path))
        done.add(path)
    for name in sorted(sd):
        if name in report.mapped:
            continue
        why = _why_unused(name, cfg)
        if why is None:
            raise InputError(f"{source}: unexpected tensor {name!r} (no counterpart in the {cfg.model.layout} layout "
                             f"with {cfg.model.num_stages} stages)")
        report.unused[name] = why
    missing = sorted("/".join(map(str, p)) for p in expected if p not in done)
    fresh_ok = ("decoder/", "coarse_overlap/") if layout != "geotransformer" else ()
    bad = [p for p in missing if not p.startswith(fresh_ok)]
    if bad:
        raise InputError(f"{source}: no reference tensor for our parameter {bad[0]!r}")
    report.fresh = sorted({p.split("/")[0] for p in missing})
    if missing:
        fresh = jax.tree.map(np.asarray, gmonet.init_params(jax.random.PRNGKey(seed), cfg.model))
        for path in expected:
            if path not in done:
                _set(params, path, _get(fresh, path))
    _check_div_term(sd, cfg, report)
    if "optimal_transport.alpha" in sd:  # the reference's fine matching (eval.lgr_grouping "reference") reads it
        alpha = float(np.asarray(sd["optimal_transport.alpha"]).reshape(()))
        cfg = cfg.replace(eval=cfg.eval.replace(lgr_ot_alpha=alpha))
        report.notes.append(f"optimal_transport.alpha = {alpha:.6g} -> eval.lgr_ot_alpha")
    return cfg, params, report


def _path_keys(path) -> list:
    return [getattr(k, "key", getattr(k, "idx", k)) for k in path]


def _check_div_term(sd, cfg: Config, report: ImportReport) -> None:
    name = "transformer.embedding.embedding.div_term"
    if name in sd:
        d = cfg.model.hidden_dim
        ours = np.exp(np.arange(0, d, 2, dtype=np.float32) * (-np.log(10000.0) / d))
        err = float(np.max(np.abs(ours - sd[name]))) if sd[name].shape == ours.shape else np.inf
        if not err < 1e-6:
            raise InputError(f"{name}: the reference's sinusoid frequencies differ from ours (max error {err:g})")
        report.notes.append(f"{name} equals our sinusoid frequencies (max error {err:.1e})")


def preset_from_meta(meta: Mapping[str, Any], inputs: Mapping[str, np.ndarray] | None = None) -> Config:
    """Our config for a reference folder's ``meta.json`` (backbone / geotransformer / model_cfg sections): the
    3DMatch preset for 4 stages, KITTI's for 5, with the fixture's voxel, radii, sigmas, groups, heads,
    neighbour limits, patch size and matching radius; widths are then read off the state_dict."""

    bb, gt = meta["backbone"], meta["geotransformer"]
    stages = int(bb["num_stages"])
    base = get_config("geotransformer_3dmatch" if stages == 4 else "geotransformer_kitti")  # the reference's
    # fine level (the second), its decoder and KPConv conventions; named after the benchmark below
    mc = meta.get("model_cfg", {})
    data = base.data.replace(
        voxel_size=float(bb["init_voxel_size"]), num_stages=stages, base_radius=float(bb["base_radius"]),
        neighbor_limits=tuple(int(v) for v in meta["neighbor_limits"]),
        matching_radius=float(mc.get("ground_truth_matching_radius", base.data.matching_radius)),
        patch_k=int(mc.get("num_points_in_patch", base.data.patch_k)), augment=False, voxelize_input=False)
    if inputs is not None:  # budgets that fit the fixture's pyramid (ours may differ by a few points per level)
        n0 = int(max(len(inputs["ref_points"]), len(inputs["src_points"])))
        tight = tuple(-(-int(np.max(inputs[f"lengths_{i}"]) * 5 // 4) // 64) * 64 for i in range(stages))
        data = data.replace(point_limit=n0, budget_ladder=(tight, (-(-n0 // 64) * 64,) * stages))
    model = base.model.replace(
        num_stages=stages, kernel_size=int(bb["kernel_size"]), init_radius=float(bb["init_radius"]),
        init_sigma=float(bb["init_sigma"]), group_norm=int(bb["group_norm"]), input_dim=int(bb["input_dim"]),
        num_heads=int(gt["num_heads"]), sigma_d=float(gt["sigma_d"]), sigma_a=float(gt["sigma_a"]),
        angle_k=int(gt["angle_k"]), reduction_a=str(gt["reduction_a"]), blocks=tuple(gt["blocks"]),
        hidden_dim=int(gt["hidden_dim"]), output_dim=int(gt["output_dim"]),
        transformer_input_dim=int(gt["input_dim"]), init_dim=int(bb["init_dim"]), fine_dim=int(bb["output_dim"]),
        encoder_channels=tuple(int(bb["init_dim"]) * 2 ** (i + 1) for i in range(stages)))
    fm, cm = meta.get("fine_matching", {}), meta.get("coarse_matching", {})
    ev = base.eval  # the reference's estimator with the folder's settings (eval.lgr_grouping "reference")
    ev = ev.replace(lgr_num_coarse=int(cm.get("num_correspondences", ev.lgr_num_coarse)),
                    lgr_topk=int(fm.get("topk", ev.lgr_topk)),
                    lgr_confidence=float(fm.get("confidence_threshold", ev.lgr_confidence)),
                    lgr_mutual=bool(fm.get("mutual", ev.lgr_mutual)),
                    lgr_acceptance_radius=float(fm.get("acceptance_radius", ev.lgr_acceptance_radius)),
                    lgr_refinements=int(fm.get("num_refinement_steps", ev.lgr_refinements)),
                    lgr_ot_iters=int(mc.get("num_sinkhorn_iterations", ev.lgr_ot_iters)))
    return base.replace(name="reference_" + ("3dmatch" if stages == 4 else "kitti"), data=data, model=model,
                        eval=ev)


def synthetic_state_dict(cfg: Config, seed: int = 0, fast: bool = False) -> dict[str, np.ndarray]:
    """A GeoTransformer state_dict with the real key names and shapes for ``cfg`` (reference layout), random
    values: what the released checkpoints look like at that width, for benchmarks and round-trip tests.
    Includes what our model does not take (cancelling biases, kernel points, ``div_term``,
    ``optimal_transport.alpha``). ``fast``: uniform(-0.1, 0.1) weights drawn in numpy on the parameters' shapes
    instead of the model's initialisation (which runs op by op: ~20 s on a CPU even at a small width)."""

    m = cfg.model.replace(layout="geotransformer", kernel_points=())
    rng = np.random.default_rng(seed)
    if fast:
        shapes = jax.eval_shape(lambda: gmonet.init_params(jax.random.PRNGKey(seed), m))
        params = jax.tree.map(lambda leaf: rng.uniform(-0.1, 0.1, leaf.shape).astype(np.float32), shapes)
    else:
        params = jax.tree.map(np.asarray, gmonet.init_params(jax.random.PRNGKey(seed), m))
    sd: dict[str, np.ndarray] = {}
    rows = _mapping(cfg.replace(model=m))
    weights = {}
    for name, path, how in rows:
        node = params
        for p in path:
            node = node.get(p) if isinstance(node, dict) else (node[p] if p < len(node) else None)
            if node is None:
                break
        if node is not None:
            sd[name] = np.ascontiguousarray(node.T if how == "T" else node, np.float32)
            weights[name] = sd[name]
    for name, _, _ in rows:  # the biases our model omits: shaped like their layer's output
        if name in sd or not name.endswith(".bias"):
            continue
        stem = name[: -len(".bias")]
        w = weights.get(stem + ".weight", weights.get(stem + ".weights"))
        if w is not None:  # KPConv weights are (K, in, out), torch Linear weights (out, in)
            out = w.shape[-1] if stem.endswith("KPConv") else w.shape[0]
            sd[name] = rng.uniform(-0.1, 0.1, out).astype(np.float32)

    for i, (name, _, _, stage, strided) in enumerate(_stage_layers(m)):
        radius = m.init_radius * 2.0 ** (stage - 1 if strided else stage)
        key = f"backbone.{reference_block_name(name)}.KPConv.kernel_points"
        sd[key] = np.asarray(layer_kernel_points(m, i, radius))
    d = m.hidden_dim
    sd["transformer.embedding.embedding.div_term"] = np.exp(np.arange(0, d, 2, dtype=np.float32)
                                                            * (-np.log(10000.0) / d)).astype(np.float32)
    sd["optimal_transport.alpha"] = np.asarray(1.0, np.float32)
    return sd


# ------------------------------------------------------------------------------------------ pyramid
def batch_from_stacked(inputs: Mapping[str, np.ndarray], num_stages: int, transform: np.ndarray | None = None):
    """The reference's stacked pyramid -> our ``Batch`` (one pair, no budget padding beyond the larger cloud).

    ``inputs``: ``points_i`` (N_i, 3) ref rows then src rows, ``lengths_i`` [n_ref, n_src], ``neighbors_i``,
    ``subsampling_i``, ``upsampling_i`` (indices into the stacked level they point at; shadow = its row count).
    Label fields are empty (zeros / no correspondences)."""

    lengths = np.stack([np.asarray(inputs[f"lengths_{i}"], np.int64) for i in range(num_stages)], axis=1)  # (2, L)
    budgets = lengths.max(axis=0)

    def split_points(i):
        p = np.asarray(inputs[f"points_{i}"], np.float32)
        n0, n1 = lengths[:, i]
        out = np.zeros((2, budgets[i], 3), np.float32)
        out[0, :n0], out[1, :n1] = p[:n0], p[n0:n0 + n1]
        return out

    def split_index(name, rows_level, into_level):
        idx = np.asarray(inputs[name], np.int64)
        r0, r1 = lengths[:, rows_level]
        i0, i1 = lengths[:, into_level]
        total = i0 + i1
        out = np.zeros((2, budgets[rows_level], idx.shape[1]), np.int32)
        for c, (rows, offset, n_into) in enumerate(((slice(0, r0), 0, i0), (slice(r0, r0 + r1), i0, i1))):
            block = idx[rows]
            local = block - offset
            bad = (block < total) & ((local < 0) | (local >= n_into))
            if bad.any():
                raise InputError(f"{name}: rows of cloud {c} index the other cloud's points")
            local = np.where(block >= total, n_into, local)
            out[c, : len(block)] = local
            out[c, len(block):] = n_into
        return out

    pts = tuple(split_points(i) for i in range(num_stages))
    nbs = tuple(split_index(f"neighbors_{i}", i, i) for i in range(num_stages))
    sub = tuple(split_index(f"subsampling_{i}", i + 1, i) for i in range(num_stages - 1))
    up = tuple(split_index(f"upsampling_{i}", i, i + 1) for i in range(num_stages - 1))
    nc, nf = budgets[-1], budgets[min(1, num_stages - 1)]
    t = np.eye(4, dtype=np.float32) if transform is None else np.asarray(transform, np.float32)
    return Batch(points=pts, lengths=lengths.astype(np.int32), neighbors=nbs, subsampling=sub, upsampling=up,
                 transform=t, fine_overlap=np.zeros((2, nf), np.float32), patches=np.zeros((2, nc, 1), np.int32),
                 patch_overlap=np.zeros((nc, nc), np.float32), corr=np.zeros((1, 2), np.int32),
                 corr_mask=np.zeros((1,), bool))


def network_batch(batch: Batch, fine_level: int, like: Batch | None = None) -> Batch:
    """``batch`` with only what the network reads: labels emptied (zeros, shadow indices, no correspondences) and
    the upsampling cut to its nearest column (the decoder reads column 0 alone). With ``like``, re-padded to its
    level budgets when they hold the pair, so that one compiled network serves both batches (the reference's
    stacked pyramid comes unpadded, 36-40 upsampling columns wide; the pipeline's is padded to its size classes).
    """
    L = batch.num_levels
    nc, nf = batch.points[L - 1].shape[1], batch.points[fine_level].shape[1]
    shadow = np.asarray(batch.lengths, np.int32)[:, fine_level]
    lean = batch._replace(
        upsampling=tuple(np.ascontiguousarray(u[:, :, :1]) for u in batch.upsampling),
        fine_overlap=np.zeros((2, nf), np.float32),
        patches=np.broadcast_to(shadow[:, None, None], (2, nc, 1)).astype(np.int32),
        patch_overlap=np.zeros((nc, nc), np.float32), corr=shadow[None].copy(), corr_mask=np.zeros((1,), bool))
    if like is None:
        return lean
    budget = tuple(p.shape[1] for p in like.points) + (like.points[-1].shape[1], 1)
    try:
        return repad_batch(lean, budget, fine_level)
    except ValueError:  # the other pyramid's budget cannot hold this one: a second compile, same numbers
        return lean


def stacked_rows(x: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Our (2, N, ...) per-cloud rows -> the reference's stacked (n_ref + n_src, ...) order."""
    x = np.asarray(x)
    return np.concatenate([x[0, : lengths[0]], x[1, : lengths[1]]], axis=0)


# ------------------------------------------------------------------------------------------ coarse matching
def coarse_matching(ref_feats: np.ndarray, src_feats: np.ndarray, num_correspondences: int,
                    dual_normalization: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's eval-mode superpoint matching (``registration.lgr.coarse_matches``) evaluated in float64
    on all superpoints: (ref indices, src indices, scores), best first."""
    with jax.enable_x64(True):
        r, s = jnp.asarray(ref_feats, jnp.float64), jnp.asarray(src_feats, jnp.float64)
        ri, si, sc = coarse_matches(r, s, jnp.ones(len(r), bool), jnp.ones(len(s), bool), num_correspondences,
                                    dual_normalization)
        return np.asarray(ri, np.int64), np.asarray(si, np.int64), np.asarray(sc, np.float64)


def reference_embedding(params: dict, points: np.ndarray, cfg, rows: int, state_dict=None) -> np.ndarray:
    """Rows ``0..rows-1`` of the geometric structure embedding as the reference computes it (with the
    projection biases our model omits, taken from ``state_dict`` when given)."""
    pts = jnp.asarray(points, jnp.float32)
    r = attention.geometric_embedding(params["transformer"]["embedding"], pts, jnp.asarray(len(points)),
                                      cfg.replace(embed_method="exact"))
    r = np.asarray(r[:rows])
    if state_dict is not None:
        for key in ("transformer.embedding.proj_d.bias", "transformer.embedding.proj_a.bias"):
            if key in state_dict:
                r = r + np.asarray(state_dict[key], np.float32)
    return r


__all__ = ["ImportReport", "batch_from_stacked", "check_state_dict_shapes", "coarse_matching",
           "config_from_state_dict", "import_state_dict", "preset_from_meta", "reference_embedding", "stacked_rows",
           "UNUSED_REASONS"]


# ------------------------------------------------------------------------------------------ folder comparison
def _rel(ours: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        raise InputError(f"shape {ours.shape} vs the reference's {ref.shape}")
    err = float(np.max(np.abs(ours - ref))) if ours.size else 0.0
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    return {"max_abs": err, "rel": err / scale if scale > 0 else err}


def row_permutation(ours: np.ndarray, ref: np.ndarray, tol: float = 1e-5) -> tuple[np.ndarray, float]:
    """For each reference row its row in ``ours`` (the same points in another order) and the largest
    distance between matched points. Raises InputError when the point sets differ (not a bijection within
    ``tol``)."""

    if len(ours) != len(ref):
        raise InputError(f"{len(ours)} points vs the reference's {len(ref)}")
    dist, idx = cKDTree(np.asarray(ours, np.float64)).query(np.asarray(ref, np.float64))
    worst = float(dist.max()) if len(dist) else 0.0
    if worst > tol or len(np.unique(idx)) != len(idx):
        raise InputError(f"point sets differ (largest nearest distance {worst:.3g}, {len(idx) - len(np.unique(idx))} "
                         "duplicates)")
    return idx, worst


def _row_sets_equal(ours_rows, ref_rows, q_pts, s_pts, n_ours, n_ref) -> tuple[int, int, int]:
    """(equal rows, rows that differ only in points tied at the row's cut-off distance, other rows)."""
    equal = tied = other = 0
    for i, (a, b) in enumerate(zip(ours_rows, ref_rows, strict=True)):
        sa, sb = set(a[a < n_ours].tolist()), set(b[b < n_ref].tolist())
        if sa == sb:
            equal += 1
            continue
        da = {j: float(np.linalg.norm(s_pts[j] - q_pts[i])) for j in sa}
        db = {j: float(np.linalg.norm(s_pts[j] - q_pts[i])) for j in sb}
        cut = min(max(da.values(), default=0.0), max(db.values(), default=0.0))
        below_a = {j for j, dj in da.items() if dj < cut - 1e-6}
        below_b = {j for j, dj in db.items() if dj < cut - 1e-6}
        if below_a == below_b:
            tied += 1
        else:
            other += 1
    return equal, tied, other


def compare_pyramid(batch, inputs: Mapping[str, np.ndarray], num_stages: int) -> tuple[dict, list[list[np.ndarray]]]:
    """Our pyramid (``batch``) against the reference's stacked one: per level and cloud the point-set match
    (``max_point_error`` in metres, ``max_point_error_rel`` relative to the largest coordinate: float32
    barycenters summed in another order differ by an ulp) and the neighbour / subsampling / upsampling rows
    compared as sets (in reference indices).
    Returns (report, perms) with perms[l][c] = our row of each reference row."""
    ref = batch_from_stacked(inputs, num_stages)
    report: dict[str, Any] = {"levels": []}
    perms: list[list[np.ndarray]] = []
    for lvl in range(num_stages):
        row = {"level": lvl, "points": [], "max_point_error": 0.0}
        perms.append([])
        for c in range(2):
            n_ours, n_ref = int(batch.lengths[c, lvl]), int(ref.lengths[c, lvl])
            if n_ours != n_ref:
                raise InputError(f"level {lvl} cloud {c}: {n_ours} points, the reference has {n_ref}")
            # float32 barycenters summed in another order differ by an ulp of the coordinates (~8e-6 at 80 m)
            scale = max(1.0, float(np.abs(ref.points[lvl][c, :n_ref]).max(initial=0.0)))
            perm, worst = row_permutation(batch.points[lvl][c, :n_ours], ref.points[lvl][c, :n_ref], tol=1e-5 * scale)
            perms[lvl].append(perm)
            row["points"].append(n_ref)
            row["max_point_error"] = max(row["max_point_error"], worst)
            row["max_point_error_rel"] = max(row.get("max_point_error_rel", 0.0), worst / scale)
        report["levels"].append(row)
    inverse = [[np.argsort(p) for p in lv] for lv in perms]  # our row -> reference row

    def to_ref(idx, into, c):
        n = int(ref.lengths[c, into])
        inv = inverse[into][c]
        return np.where(idx < n, inv[np.minimum(idx, n - 1)], n)

    for kind, pairs in (("neighbors", [(l, l) for l in range(num_stages)]),
                        ("subsampling", [(l + 1, l) for l in range(num_stages - 1)]),
                        ("upsampling", [(l, l + 1) for l in range(num_stages - 1)])):
        for k, (rows, into) in enumerate(pairs):
            ours_arr, ref_arr = getattr(batch, kind)[k], getattr(ref, kind)[k]
            tot = {"equal": 0, "tied": 0, "other": 0}
            for c in range(2):
                n_rows, n_into = int(ref.lengths[c, rows]), int(ref.lengths[c, into])
                ours_rows = to_ref(ours_arr[c, :n_rows][perms[rows][c]], into, c)
                if kind == "upsampling":  # only column 0 (the nearest) is used by the network
                    a, b = ours_rows[:, 0], ref_arr[c, :n_rows, 0]
                    q, sp = ref.points[rows][c, :n_rows], ref.points[into][c]
                    da = np.linalg.norm(sp[np.minimum(a, n_into - 1)] - q, axis=1)
                    db = np.linalg.norm(sp[np.minimum(b, n_into - 1)] - q, axis=1)
                    eq = a == b
                    tie = ~eq & (np.abs(da - db) < 1e-6)
                    tot["equal"] += int(eq.sum())
                    tot["tied"] += int(tie.sum())
                    tot["other"] += int((~eq & ~tie).sum())
                    continue
                e, t, o = _row_sets_equal(ours_rows, ref_arr[c, :n_rows], ref.points[rows][c],
                                          ref.points[into][c], n_into, n_into)
                tot["equal"] += e
                tot["tied"] += t
                tot["other"] += o
            report["levels"][rows].setdefault(kind, tot)
    return report, perms


_FOLDER_FILES = ("snapshot.pth.tar", "inputs.npz", "taps.npz", "meta.json")


def _read_folder(folder: Path) -> tuple[dict, dict, dict, dict]:
    """(meta, inputs, taps, state_dict) of a reference folder; InputError naming a missing file."""
    for name in _FOLDER_FILES:
        if not (folder / name).is_file():
            raise InputError(f"{folder}: no {name} (a reference folder holds {', '.join(_FOLDER_FILES)})")
    meta = json.loads((folder / "meta.json").read_text())
    with np.load(folder / "inputs.npz", allow_pickle=False) as z:
        inputs = {k: z[k] for k in z.files}
    with np.load(folder / "taps.npz", allow_pickle=False) as z:
        taps = {k: z[k] for k in z.files}
    snapshot = folder / "snapshot.pth.tar"
    sd = load_state_dict(snapshot, check=lambda infos: check_state_dict_shapes(infos, str(snapshot)))
    return meta, inputs, taps, sd


def _network_tapper(params: dict, m):
    """-> ``taps(batch, perms=None)``: (our value of every reference tap in the reference's stacked row order, the
    two clouds' coarse features, seconds, the network's ``Outputs``). ``perms``: per level and cloud, our row of
    each reference row."""
    L, cl, fl = m.num_stages, m.num_stages - 1, m.fine_level
    params_j = jax.tree.map(jnp.asarray, params)
    run = jax.jit(lambda p, b: _apply_with_taps(p, b, m))

    def taps(batch, perms=None):
        t0 = time.perf_counter()
        out, ours = jax.device_get(run(params_j, jax.tree.map(jnp.asarray, batch)))
        seconds = time.perf_counter() - t0
        lengths = np.asarray(batch.lengths)

        def rows(x, level):
            per = [np.asarray(x[c, : lengths[c, level]]) for c in range(2)]
            if perms is not None:
                per = [per[c][perms[level][c]] for c in range(2)]
            return np.concatenate(per, axis=0), per

        values = {}
        for name, _, _, level, _ in _stage_layers(m):
            values[f"backbone.{reference_block_name(name)}"] = rows(ours[name], level)[0]
        for level in range(L - 2, fl - 1, -1):
            values[f"backbone.decoder{level + 1}"] = rows(ours[f"dec{level}"], level)[0]
        _, tr = rows(ours["transformer"], cl)
        values["transformer.0"], values["transformer.1"] = tr[0][None], tr[1][None]
        _, cf = rows(out.coarse_feats, cl)
        values["out.ref_feats_c"], values["out.src_feats_c"] = cf
        _, ff = rows(ours[f"dec{fl}"], fl)
        values["out.ref_feats_f"], values["out.src_feats_f"] = ff
        return values, cf, seconds, out

    return taps


def _tap_errors(values: dict, taps: dict) -> dict[str, dict[str, float]]:
    return {key: _rel(value, taps[key]) for key, value in values.items() if key in taps}


def _embedding_taps(params, ref_batch: Batch, m, taps: dict, sd) -> dict[str, np.ndarray]:
    """The embedding rows as the reference computes them (with the biases our attention omits: they cancel)."""
    cl, out = m.num_stages - 1, {}
    for c, side in enumerate(("ref", "src")):
        key = f"embedding_{side}_rows16"
        if key in taps:
            n = int(ref_batch.lengths[c, cl])
            out[key] = reference_embedding(params, ref_batch.points[cl][c, :n], m, taps[key].shape[0], sd)
    return out


def _coarse_agreement(coarse, taps: dict, meta: dict) -> dict[str, Any]:
    """Our top-k superpoint matches from our coarse features against the reference's (ties aside)."""
    k = len(taps["out.ref_node_corr_indices"])
    dual = bool(meta.get("coarse_matching", {}).get("dual_normalization", True))
    ri, si, sc = coarse_matching(coarse[0], coarse[1], k, dual)
    ref_pairs = np.stack([taps["out.ref_node_corr_indices"], taps["out.src_node_corr_indices"]], 1)
    return _set_agreement(np.stack([ri, si], 1), ref_pairs, sc)


def _pipeline_report(ours_batch: Batch, ref_batch: Batch, inputs: dict, taps: dict, cfg: Config, network_taps
                     ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Our own pyramid of the two input clouds against the reference's (point sets, row sets), the taps through
    it (informative), and the GT superpoint correspondences when the folder has them."""
    L, fl = cfg.model.num_stages, cfg.model.fine_level
    pyr, perms = compare_pyramid(ours_batch, inputs, L)
    pvalues, _, _, outputs = network_taps(network_batch(ours_batch, fl), perms)
    pyr["taps"] = _tap_errors(pvalues, taps)
    pyr["max_rel"] = max(v["rel"] for v in pyr["taps"].values())
    gt = None
    if "out.gt_node_corr_indices" in taps:
        ref_points = [[ref_batch.points[lv][c, : ref_batch.lengths[c, lv]] for c in range(2)] for lv in range(L)]
        gt = _gt_node_corr(ours_batch, perms, taps, fl, cfg.data.matching_radius, cfg.data.patch_k, ref_points)
    return pyr, gt, outputs


def _pyramid_patches(batch: Batch, cfg: Config, num_rows: int) -> np.ndarray:
    """Our superpoint patches (``data.labels.superpoint_patches``) of a batch's own pyramid, (2, num_rows, k)
    padded with each cloud's fine count (the reference's stacked pyramid comes without patches)."""
    fl, cl = cfg.model.fine_level, cfg.model.num_stages - 1
    out = np.empty((2, num_rows, cfg.data.patch_k), np.int32)
    for c in range(2):
        nf, nc = (int(batch.lengths[c, lv]) for lv in (fl, cl))
        out[c] = nf
        out[c, :nc] = superpoint_patches(np.asarray(batch.points[fl][c, :nf]), np.asarray(batch.points[cl][c, :nc]),
                                         cfg.data.patch_k)
    return out


def _registration_report(outputs, patches: np.ndarray, lengths: np.ndarray, taps: dict, cfg: Config,
                         tolerance: float) -> dict[str, Any]:
    """The reference layout's estimator on device (``eval.lgr_grouping = "reference"``:
    ``registration.lgr.register_reference``: coarse matching, learnable OT with dustbin, mutual top-k, LGR) from
    our network's outputs and patches, against the reference's correspondences and estimated transform."""
    fl = cfg.model.fine_level
    res, corr = jax.device_get(register_lgr(jax.tree.map(jnp.asarray, outputs), jnp.asarray(patches),
                                            jnp.asarray(lengths), fl, LGRConfig.from_eval(cfg.eval)))
    keep = np.asarray(corr.weights).reshape(-1) > 0
    ours_ref, ours_src = (np.asarray(x).reshape(-1, 3)[keep] for x in (corr.ref, corr.src))
    a, c = _point_pairs(ours_ref, ours_src), _point_pairs(taps["out.ref_corr_points"], taps["out.src_corr_points"])
    out = {"correspondences": int(keep.sum()), "reference_correspondences": len(c),
           "jaccard": len(a & c) / max(len(a | c), 1), "lgr_ok": bool(res.ok), "num_inliers": int(res.num_inliers),
           "estimated_transform": _rel(np.asarray(res.transform), taps["out.estimated_transform"])}
    out["ok"] = bool(out["jaccard"] >= 0.98 and out["estimated_transform"]["rel"] <= 10 * tolerance)
    return out


def _point_pairs(ref: np.ndarray, src: np.ndarray) -> set[tuple]:
    """Correspondences as a set of rounded (ref point, src point) rows (ties of a top-k may differ)."""
    return {tuple(np.round(np.r_[a, c], 5)) for a, c in zip(np.asarray(ref), np.asarray(src), strict=True)}


def _checks(result: dict[str, Any], tolerance: float, pipeline: bool) -> dict[str, bool]:
    checks = {"taps": result["max_rel"] <= tolerance,
              "coarse_matching": result.get("coarse_matching", {}).get("ok", True),
              "fine_matching": result.get("fine_matching", {}).get("ok", True),
              "registration": result.get("registration", {}).get("ok", True)}
    if pipeline:
        checks["pyramid"] = all(lv.get(kind, {}).get("other", 0) == 0 and lv["max_point_error_rel"] <= 1e-6
                                for lv in result["pipeline"]["levels"]
                                for kind in ("neighbors", "subsampling", "upsampling"))
        checks["gt_node_corr"] = result.get("gt_node_corr", {}).get("ok", True)
    return checks


def compare_folder(folder, *, tolerance: float = 1e-4, pipeline: bool = True) -> dict[str, Any]:
    """Everything ``experiments.compare_reference`` reports for one reference folder (layout of
    ``shared/reference/*``: ``snapshot.pth.tar``, ``inputs.npz``, ``taps.npz``, ``meta.json``).

    Phases: import the snapshot; our network on the reference's pyramid (every tap, the embedding as the reference
    computes it, the coarse matching); with ``pipeline``, our own pyramid of the input clouds against the
    reference's; the fine matching and LGR on the folder's own patches; the checks against ``tolerance``."""
    folder = Path(folder)
    meta, inputs, taps, sd = _read_folder(folder)
    preset = preset_from_meta(meta, inputs)
    cfg, params, report = import_state_dict(sd, preset, source=str(folder / "snapshot.pth.tar"))
    m = cfg.model
    result: dict[str, Any] = {
        "reference": str(folder),
        "config": {"preset": preset.name, "stages": m.num_stages, "init_dim": m.init_dim, "hidden_dim": m.hidden_dim},
        "import": {"mapped": len(report.mapped), "unused": report.unused, "fresh": report.fresh}}
    network_taps = _network_tapper(params, m)
    ref_batch = batch_from_stacked(inputs, m.num_stages, inputs.get("transform"))
    ours_batch = None
    if pipeline:
        sample = PairSample(src=inputs["src_points"], ref=inputs["ref_points"], transform=inputs["transform"],
                            meta={"scene": "reference", "src_id": 1, "ref_id": 0})
        ours_batch = make_batch(sample, cfg.data, training=False)
    values, coarse, result["seconds_reference_pyramid"], ref_outputs = network_taps(
        network_batch(ref_batch, m.fine_level, like=ours_batch))
    values.update(_embedding_taps(params, ref_batch, m, taps, sd))
    result["taps"] = _tap_errors(values, taps)
    result["max_rel"] = max(v["rel"] for v in result["taps"].values())
    if "out.ref_node_corr_indices" in taps:
        result["coarse_matching"] = _coarse_agreement(coarse, taps, meta)
    registers = "out.estimated_transform" in taps and cfg.eval.lgr_grouping == "reference"
    if registers:  # the reference's pyramid, with our patches of it
        patches = _pyramid_patches(ref_batch, cfg, ref_outputs.coarse_mask.shape[1])
        result["registration"] = _registration_report(ref_outputs, patches, ref_batch.lengths, taps, cfg, tolerance)
    if pipeline:
        result["pipeline"], gt, outputs = _pipeline_report(ours_batch, ref_batch, inputs, taps, cfg, network_taps)
        if gt is not None:
            result["gt_node_corr"] = gt
        if registers:  # informative: rows near tied neighbourhoods of our pyramid differ
            result["pipeline"]["registration"] = _registration_report(outputs, ours_batch.patches, ours_batch.lengths,
                                                                      taps, cfg, tolerance)
    if "out.matching_scores" in taps and "fine_matching" in meta:
        fine = compare_fine_matching(folder, state_dict=sd)
        fine["ok"] = bool(fine["log_assignment"]["rel"] <= tolerance and fine["jaccard"] >= 0.99
                          and fine["estimated_transform"]["rel"] <= 10 * tolerance)
        result["fine_matching"] = fine
    result["tolerance"] = tolerance
    result["checks"] = _checks(result, tolerance, pipeline)
    result["ok"] = all(result["checks"].values())
    return result


def _apply_with_taps(params, batch, model_cfg):

    taps: dict = {}
    out = gmonet.apply(params, batch, model_cfg, taps=taps)
    return out, taps


def _set_agreement(ours: np.ndarray, ref: np.ndarray, scores: np.ndarray) -> dict[str, Any]:
    """Two top-k lists of index pairs as sets: equal, or differing only in entries tied with the k-th score."""
    a, b = set(map(tuple, ours.tolist())), set(map(tuple, ref.tolist()))
    common = len(a & b)
    kth = float(scores[-1]) if len(scores) else 0.0
    # entries of ours not in the reference's list must sit at the cut-off score (a tie), else it is a real mismatch
    extra = [float(s) for (i, j), s in zip(ours.tolist(), scores, strict=True) if (i, j) not in b]
    ties = all(abs(s - kth) <= 1e-5 * max(abs(kth), 1e-30) for s in extra)
    return {"k": len(ref), "common": common, "only_ours": len(a - b), "only_reference": len(b - a),
            "ok": bool(common == len(b) or ties)}


def _tie_nodes(batch, fine_level: int, radius: float, tol: float = 1e-4) -> list[set[int]]:
    """Per cloud, our superpoints whose patch holds a fine point at a float32 tie of the GT patch overlap: a
    point about equally near two superpoints, or a point whose distance to a point of the other cloud (GT
    transform applied) is within ``tol`` of ``radius``. The reference decides both with float32
    |a|^2 - 2ab + |b|^2 on coordinates of a few metres, whose rounding (~1e-6 m^2) moves a distance near 5 cm
    by up to ~5e-5 m: ``tol`` = 1e-4 m covers it."""


    lengths, cl = np.asarray(batch.lengths), len(batch.points) - 1
    fine = [np.asarray(batch.points[fine_level][c, : lengths[c, fine_level]], np.float64) for c in range(2)]
    nodes = [np.asarray(batch.points[cl][c, : lengths[c, cl]], np.float64) for c in range(2)]
    fine[1] = apply_transform(fine[1], np.asarray(batch.transform, np.float64))
    nodes_moved = [nodes[0], apply_transform(nodes[1], np.asarray(batch.transform, np.float64))]
    out = []
    for c in range(2):
        d, i = cKDTree(nodes_moved[c]).query(fine[c], k=2)
        tied = set(i[d[:, 1] - d[:, 0] < tol].ravel().tolist())
        other = cKDTree(fine[1 - c])
        near = other.query_ball_point(fine[c], radius + tol)
        for p, cand in enumerate(near):
            if cand and np.any(np.abs(np.linalg.norm(fine[1 - c][cand] - fine[c][p], axis=1) - radius) < tol):
                tied.add(int(i[p, 0]))
        out.append(tied)
    return out


def _gt_node_corr(batch, perms: list[list[np.ndarray]], taps: Mapping[str, np.ndarray], fine_level: int,
                  radius: float, patch_k: int, reference_points) -> dict[str, Any]:
    """Our GT superpoint-patch overlaps against the reference's list, in reference superpoint indices.

    Checks: (1) the definition - the reference's float32 arithmetic
    (:func:`patch_overlaps_reference_arithmetic`) on its own pyramid (``reference_points[level][cloud]``) gives
    exactly its list (pairs as a set, overlaps to 1e-6); (2) our labels (``batch.patch_overlap``, exact
    distances, our pyramid) contain every reference pair and differ only in pairs that involve a superpoint at a
    float32 tie (:func:`_tie_nodes`), which the reference decides by rounding."""
    cl = len(batch.points) - 1
    perm_c = perms[cl]
    po = np.asarray(batch.patch_overlap)
    n0, n1 = len(perm_c[0]), len(perm_c[1])
    ours = po[:n0, :n1][np.ix_(perm_c[0], perm_c[1])]  # reference superpoint order
    ref_idx, ref_ov = taps["out.gt_node_corr_indices"], taps["out.gt_node_corr_overlaps"]
    ref_value = {tuple(p): float(v) for p, v in zip(ref_idx.tolist(), ref_ov, strict=True)}
    a = set(map(tuple, np.argwhere(ours > 0).tolist()))
    differing = sorted((a ^ set(ref_value)) | {p for p in a & set(ref_value) if abs(ours[p] - ref_value[p]) > 1e-6})
    ties = _tie_nodes(batch, fine_level, radius)
    inv = [np.argsort(perm_c[c]) for c in range(2)]  # our superpoint -> reference superpoint
    ties_ref = [{int(inv[c][t]) for t in ties[c]} for c in range(2)]
    unexplained = [p for p in differing if p[0] not in ties_ref[0] and p[1] not in ties_ref[1]]
    common = a & set(ref_value)
    err = max((abs(float(ours[p]) - ref_value[p]) for p in common), default=0.0)
    # the definition: the reference's own float32 arithmetic on its own pyramid must give exactly its list;
    # on ours (equal up to an ulp) it is reported (an ulp can flip a point equidistant from two superpoints)
    lengths = np.asarray(batch.lengths)
    pf, pc = perms[fine_level], perms[cl]
    ours_pyr = ([np.asarray(batch.points[fine_level][c, : lengths[c, fine_level]])[pf[c]] for c in range(2)],
                [np.asarray(batch.points[cl][c, : lengths[c, cl]])[pc[c]] for c in range(2)])
    ref_pyr = ([np.asarray(reference_points[fine_level][c]) for c in range(2)],
               [np.asarray(reference_points[cl][c]) for c in range(2)])

    def oracle_vs_reference(fine, nodes):
        o = patch_overlaps_reference_arithmetic(fine, nodes, np.asarray(batch.transform), patch_k, radius)
        common_o = set(o) & set(ref_value)
        e = max((abs(o[p] - ref_value[p]) for p in common_o), default=0.0)
        return {"pairs": len(o), "common": len(common_o), "max_overlap_error": e,
                "ok": set(o) == set(ref_value) and e <= 1e-6}

    definition = oracle_vs_reference(*ref_pyr)
    return {"ours": len(a), "reference": len(ref_value), "common": len(common), "differing": len(differing),
            "differing_at_ties": len(differing) - len(unexplained), "max_overlap_error": err,
            "tie_superpoints": [len(t) for t in ties], "reference_arithmetic": definition,
            "reference_arithmetic_on_our_pyramid": oracle_vs_reference(*ours_pyr),
            "ok": definition["ok"] and len(common) == len(ref_value) and not unexplained}


def _sq_expansion(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The reference's float32 squared distances |a|^2 - 2 a.b + |b|^2, clamped at 0: (..., N, 3), (..., M, 3)."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    sq = (a * a).sum(-1)[..., :, None] - 2.0 * (a @ np.swapaxes(b, -1, -2)) + (b * b).sum(-1)[..., None, :]
    return np.maximum(sq, np.float32(0.0))


def patch_overlaps_reference_arithmetic(fine: list[np.ndarray], nodes: list[np.ndarray], transform: np.ndarray,
                                        patch_k: int, radius: float) -> dict[tuple[int, int], float]:
    """GT superpoint-patch overlaps computed the way the reference computes them, in float32 with its distance
    formula: each fine point to its nearest superpoint, patches of the ``patch_k`` nearest assigned points,
    pairs whose enclosing spheres (+ radius) intersect, overlap = mean of the two patches' fractions of points with
    a partner closer than ``radius``. ``fine`` / ``nodes``: per cloud (ref, src), src in its own frame. An oracle
    for :func:`_gt_node_corr`: on the reference's own points it must reproduce its list."""
    t = np.asarray(transform, np.float32)
    fine = [np.asarray(fine[0], np.float32), np.asarray(fine[1], np.float32) @ t[:3, :3].T + t[:3, 3]]
    nodes = [np.asarray(nodes[0], np.float32), np.asarray(nodes[1], np.float32) @ t[:3, :3].T + t[:3, 3]]
    patches, masks, max_d = [], [], []
    for f, n in zip(fine, nodes, strict=True):
        sq = _sq_expansion(n, f)  # (M, N)
        owner = np.argmin(sq, axis=0)  # (N,) first index among equal values, as torch
        masked = np.where(owner[None, :] == np.arange(len(n))[:, None], sq, np.float32(1e12))
        k = min(patch_k, f.shape[0])
        idx = np.argsort(masked, axis=1, kind="stable")[:, :k]  # (M, k)
        mask = owner[idx] == np.arange(len(n))[:, None]
        d = np.linalg.norm(f[idx] - n[:, None, :], axis=-1)
        patches.append(f[idx])
        masks.append(mask)
        max_d.append(np.where(mask, d, 0.0).max(axis=1))
    centre = np.sqrt(_sq_expansion(nodes[0], nodes[1]))
    cand = np.argwhere(max_d[0][:, None] + max_d[1][None, :] + np.float32(radius) - centre > 0)
    out = {}
    r2 = np.float32(radius) ** 2
    for i, j in cand:
        d = _sq_expansion(patches[0][i], patches[1][j])
        both = masks[0][i][:, None] & masks[1][j][None, :]
        hit = (d < r2) & both
        n0, n1 = masks[0][i].sum(), masks[1][j].sum()
        if n0 == 0 or n1 == 0:  # an empty patch: the reference's 0 / 0 is NaN, never > 0
            continue
        ov = 0.5 * (hit.any(1).sum() / n0 + hit.any(0).sum() / n1)
        if ov > 0:
            out[(int(i), int(j))] = float(ov)
    return out


def _fixture_alpha(folder: Path, state_dict: Mapping[str, np.ndarray] | None = None) -> float:
    """``optimal_transport.alpha`` of a reference folder: from ``state_dict`` when given, else its optional
    ``state_dict.npz``, else ``snapshot.pth.tar`` (which holds the same tensors); InputError when none has it."""
    if state_dict is None:
        npz = folder / "state_dict.npz"
        if npz.is_file():
            with np.load(npz, allow_pickle=False) as z:
                state_dict = {"optimal_transport.alpha": z["optimal_transport.alpha"]} \
                    if "optimal_transport.alpha" in z.files else {}
            source = npz
        else:
            source = folder / "snapshot.pth.tar"
            state_dict = load_state_dict(source)
    else:
        source = folder / "snapshot.pth.tar"
    if "optimal_transport.alpha" not in state_dict:
        raise InputError(f"{source}: no tensor 'optimal_transport.alpha' (the reference's fine-matching dustbin "
                         "score)")
    value = np.asarray(state_dict["optimal_transport.alpha"])
    if value.size != 1:
        raise InputError(f"{source}: tensor 'optimal_transport.alpha' has shape {value.shape}, expected a scalar")
    return float(value.reshape(()))


def compare_fine_matching(folder, state_dict: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
    """The reference's fine matching and LGR (``registration.lgr``: log-domain OT with dustbin, top-k selection,
    count-scored LGR) on a reference folder's own coarse matches, patches and fine features, against its taps.

    The inputs are the reference's (``out.*_node_corr_knn_points/masks``, the fine features ``out.*_feats_f``
    gathered at the patch points, ``optimal_transport.alpha``, the ``fine_matching`` settings of ``meta.json``),
    so this checks the matching stage alone. Returns the relative error of the log assignment on real entries,
    the agreement of the selected correspondences (``jaccard``; ties in the top-k may differ), the relative errors
    of their points and scores when the sets are equal, and of the estimated transform. ``state_dict``: the
    folder's tensors when already read (default: ``state_dict.npz`` when the folder has one, else the snapshot)."""

    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    fm = meta["fine_matching"]
    iters = int(meta.get("model_cfg", {}).get("num_sinkhorn_iterations", 100))
    with np.load(folder / "taps.npz", allow_pickle=False) as z:
        taps = {k: z[k] for k in z.files}
    with np.load(folder / "inputs.npz", allow_pickle=False) as z:
        fine_level = 1  # the reference's fine level
        pts, lengths = z[f"points_{fine_level}"], z[f"lengths_{fine_level}"]
    alpha = _fixture_alpha(folder, state_dict)
    clouds = {"ref": pts[: lengths[0]], "src": pts[lengths[0]: lengths[0] + lengths[1]]}
    feats = {}
    for side in ("ref", "src"):
        knn, mask = taps[f"out.{side}_node_corr_knn_points"], taps[f"out.{side}_node_corr_knn_masks"]
        d, idx = cKDTree(clouds[side]).query(knn.reshape(-1, 3))
        rows = taps[f"out.{side}_feats_f"][idx].reshape(knn.shape[:2] + (-1,))
        if not np.all(d.reshape(mask.shape)[mask] < 1e-6):
            raise InputError(f"{folder}: a {side} patch point is not a fine point of inputs.npz")
        feats[side] = np.where(mask[..., None], rows, 0.0).astype(np.float32)
    rm, sm = (taps[f"out.{s}_node_corr_knn_masks"] for s in ("ref", "src"))
    knn_r, knn_s = taps["out.ref_node_corr_knn_points"], taps["out.src_node_corr_knn_points"]
    match = reference_patch_matching(jnp.asarray(knn_r), jnp.asarray(feats["ref"]), jnp.asarray(rm),
                                     jnp.asarray(knn_s), jnp.asarray(feats["src"]), jnp.asarray(sm), alpha,
                                     topk=int(fm["topk"]), threshold=float(fm["confidence_threshold"]),
                                     mutual=bool(fm["mutual"]), iters=iters)
    log_assign = np.asarray(match.log_assignment)
    want = taps["out.matching_scores"]
    with_bin = lambda m: np.concatenate([np.asarray(m), np.ones((len(want), 1), bool)], 1)  # noqa: E731
    real = with_bin(rm)[:, :, None] & with_bin(sm)[:, None, :]  # real points and the dustbins
    ot_err = _rel(log_assign[real], want[real])
    # the selected slots in the reference's order (torch.nonzero: patch pair, then row-major within it)
    w = np.asarray(match.weights)
    b, slot = np.nonzero(w > 0)
    order = np.lexsort((np.asarray(match.index)[b, slot], b))
    b, slot = b[order], slot[order]
    ours_ref, ours_src, ours_w = (np.asarray(match.ref)[b, slot], np.asarray(match.src)[b, slot], w[b, slot])
    a, c = _point_pairs(ours_ref, ours_src), _point_pairs(taps["out.ref_corr_points"], taps["out.src_corr_points"])
    out = {"reference": str(folder), "log_assignment": ot_err, "correspondences": int(len(b)),
           "reference_correspondences": int(len(taps["out.ref_corr_points"])),
           "jaccard": len(a & c) / max(len(a | c), 1)}
    if len(b) == len(taps["out.ref_corr_points"]):
        out["ref_corr_points"] = _rel(ours_ref, taps["out.ref_corr_points"])
        out["src_corr_points"] = _rel(ours_src, taps["out.src_corr_points"])
        out["corr_scores"] = _rel(ours_w, taps["out.corr_scores"])
    # LGR on the selected correspondences, one group per patch pair (the reference's chunks)
    res = lgr(match.src, match.ref, match.weights, acceptance_radius=float(fm["acceptance_radius"]),
              num_refinements=int(fm["num_refinement_steps"]), min_inliers=1)
    est = np.asarray(res.transform)
    out["estimated_transform"] = _rel(est, taps["out.estimated_transform"])
    out["lgr_ok"] = bool(res.ok)
    return out
