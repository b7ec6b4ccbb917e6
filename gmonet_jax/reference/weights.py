"""GeoTransformer's weights as ours: a reference ``state_dict`` -> ``(Config, params, ImportReport)``.

:func:`import_state_dict` takes a GeoTransformer ``state_dict`` (``name -> array``, e.g. from
:func:`gmonet_jax.torch_checkpoint.load_state_dict`) for the 3DMatch (4 stages) or KITTI (5 stages) model at any
width. The widths (init dim, encoder channels, transformer dims, block pattern, fine dim) and every KPConv layer's
kernel points are read off the tensors (:func:`config_from_state_dict`); what shapes cannot tell (group-norm
groups, heads, radii, sigmas) comes from the preset and is checked against the shapes. Every reference tensor is
mapped or listed as unused with its reason (:data:`UNUSED_REASONS` and the cancelling biases); a state_dict of
another layout is refused with a message naming the first tensor that does not fit
(:func:`check_state_dict_shapes` does it on shapes alone, before a file's tensors are read).
:func:`synthetic_state_dict` is the mapping run backwards: the real key names and shapes with random values.

Conventions differ in three places, all options of ``ModelConfig`` that the import sets:
``layout="geotransformer"`` (decoder from the backbone's coarse features, no overlap heads; for GMONet's layout the
decoder and overlap head are freshly initialised), ``conventions="reference"`` (KPConv's neighbour count and the
max-pool padding), ``kernel_points`` (the imported per-layer kernel points).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from gmonet_jax.config import Config, validate_config
from gmonet_jax.errors import InputError
from gmonet_jax.model import gmonet
from gmonet_jax.model.backbone import _stage_layers, layer_kernel_points, layer_names, reference_block_name

__all__ = ["UNUSED_REASONS", "ImportReport", "check_state_dict_shapes", "config_from_state_dict", "import_state_dict",
           "synthetic_state_dict"]

#: reference tensors that have no counterpart in our params, with the reason
UNUSED_REASONS = {
    "transformer.embedding.embedding.div_term": "constant buffer of the sinusoidal embedding (checked equal to ours)",
    "optimal_transport.alpha": "dustbin score of the reference's learnable optimal transport in fine matching "
                               "(not part of the feature network: carried as eval.lgr_ot_alpha)",
}
_CANCEL_SOFTMAX = "adds a constant to every attention score of a row; cancels in the softmax"
_CANCEL_GN = "per-channel bias before a GroupNorm with one channel per group; cancels in the normalisation"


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
