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
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from gmonet_jax.config import Config, validate_config
from gmonet_jax.errors import InputError

#: reference tensors that have no counterpart in our params, with the reason
UNUSED_REASONS = {
    "transformer.embedding.embedding.div_term": "constant buffer of the sinusoidal embedding (checked equal to ours)",
    "optimal_transport.alpha": "dustbin score of the reference's learnable optimal transport in fine matching "
                               "(not part of the feature network)",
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


def config_from_state_dict(sd: Mapping[str, np.ndarray], preset: Config, *, layout: str = "geotransformer",
                           source: str = "state_dict") -> Config:
    """``preset`` with the model's widths, block pattern and kernel points read off ``sd``.

    The number of encoder stages must equal the preset's (3DMatch: 4, KITTI: 5): the error names the tensor."""
    stages = _stages(sd)
    if "backbone.encoder1_1.KPConv.weights" not in sd:
        raise InputError(f"{source}: no tensor 'backbone.encoder1_1.KPConv.weights' - not a GeoTransformer "
                         "state_dict (its keys start with " + ", ".join(sorted(sd)[:3]) + " ...)")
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
    fine_level = preset.model.fine_level
    fine_dim = _shape(sd, f"backbone.decoder{fine_level + 1}.mlp.weight", source)[0]
    model = preset.model.replace(
        num_stages=stages, input_dim=cin, init_dim=init_dim, kernel_size=k, encoder_channels=tuple(channels),
        transformer_input_dim=t_in, hidden_dim=hidden, output_dim=out_dim, blocks=tuple(blocks),
        fine_dim=fine_dim, layout=layout, conventions="reference",
        kernel_points=tuple(_kernel_points(sd, preset.model.replace(num_stages=stages), source)))
    cfg = preset.replace(model=model, loss=preset.loss.replace(use_overlap=layout != "geotransformer"))
    for c in (init_dim, *channels, *[c // 4 for c in channels]):
        if c % model.group_norm:
            raise InputError(f"{source}: {c} channels are not divisible by the preset's group_norm = "
                             f"{model.group_norm} groups; give --set model.group_norm=N (the reference's config)")
    return validate_config(cfg, source=source)


def _kernel_points(sd, model, source) -> list[tuple]:
    from gmonet_jax.model.backbone import layer_names, reference_block_name

    out = []
    for name in layer_names(model):
        kp_name = f"backbone.{reference_block_name(name)}.KPConv.kernel_points"
        pts = np.asarray(sd[kp_name], np.float64) if kp_name in sd else None
        if pts is None or pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"{source}: missing or malformed kernel points {kp_name!r}")
        out.append(tuple(tuple(float(v) for v in row) for row in pts))
    return out


# ------------------------------------------------------------------------------------------ state_dict -> params
def _mapping(cfg: Config) -> list[tuple[str, tuple, str]]:
    """(reference tensor, our path, how) for every parameter our model takes; ``how`` is "T" (torch Linear
    (out, in) -> (in, out)) or "" (as is)."""
    from gmonet_jax.model.backbone import layer_names, reference_block_name

    m = cfg.model
    rows = []
    for name in layer_names(m):
        ref = f"backbone.{reference_block_name(name)}"
        enc = ("encoder", name)
        rows += [(f"{ref}.KPConv.weights", enc + ("kpconv", "w"), ""), (f"{ref}.KPConv.bias", enc + ("kpconv", "b"), "")]
        norm = "norm" if name == "conv0" else "norm_conv"
        rows += [(f"{ref}.{norm}.norm.weight", enc + ("norm", "scale"), ""),
                 (f"{ref}.{norm}.norm.bias", enc + ("norm", "bias"), "")]
        for ours, theirs in (("unary1", "unary1"), ("unary2", "unary2"), ("shortcut", "unary_shortcut")):
            rows += [(f"{ref}.{theirs}.mlp.weight", enc + (ours, "linear", "w"), "T"),
                     (f"{ref}.{theirs}.mlp.bias", enc + (ours, "linear", "b"), ""),
                     (f"{ref}.{theirs}.norm.norm.weight", enc + (ours, "norm", "scale"), ""),
                     (f"{ref}.{theirs}.norm.norm.bias", enc + (ours, "norm", "bias"), "")]
    if m.layout == "geotransformer":
        for level in range(m.num_stages - 2, m.fine_level - 1, -1):
            ref, dec = f"backbone.decoder{level + 1}", ("decoder", f"dec{level}")
            rows += [(f"{ref}.mlp.weight", dec + ("linear", "w"), "T"), (f"{ref}.mlp.bias", dec + ("linear", "b"), ""),
                     (f"{ref}.norm.norm.weight", dec + ("norm", "scale"), ""),
                     (f"{ref}.norm.norm.bias", dec + ("norm", "bias"), "")]
    t = ("transformer",)
    rows += [("transformer.embedding.proj_d.weight", t + ("embedding", "proj_d", "w"), "T"),
             ("transformer.embedding.proj_a.weight", t + ("embedding", "proj_a", "w"), "T")]
    for ours, theirs in (("in_proj", "in_proj"), ("out_proj", "out_proj")):
        rows += [(f"transformer.{theirs}.weight", t + (ours, "w"), "T"), (f"transformer.{theirs}.bias", t + (ours, "b"), "")]
    for i, _ in enumerate(m.blocks):
        ref, blk = f"transformer.transformer.layers.{i}", t + ("blocks", i)
        for ours, theirs in (("q", "attention.attention.proj_q"), ("k", "attention.attention.proj_k"),
                             ("v", "attention.attention.proj_v"), ("g", "attention.attention.proj_p"),
                             ("out", "attention.linear"), ("ff1", "output.expand"), ("ff2", "output.squeeze")):
            rows += [(f"{ref}.{theirs}.weight", blk + (ours, "w"), "T"), (f"{ref}.{theirs}.bias", blk + (ours, "b"), "")]
        for ours, theirs in (("norm1", "attention.norm"), ("norm2", "output.norm")):
            rows += [(f"{ref}.{theirs}.weight", blk + (ours, "scale"), ""), (f"{ref}.{theirs}.bias", blk + (ours, "bias"), "")]
    return rows


def _set(tree, path, value):
    for p in path[:-1]:
        tree = tree[p]
    tree[path[-1]] = value


def _why_unused(name: str, cfg: Config) -> str | None:
    if name in UNUSED_REASONS:
        return UNUSED_REASONS[name]
    if name.endswith(".KPConv.kernel_points"):
        return "kernel points: imported into model.kernel_points (fixed, not a parameter)"
    if name.endswith(("proj_k.bias", "proj_p.bias")) or name in ("transformer.embedding.proj_d.bias",
                                                                 "transformer.embedding.proj_a.bias"):
        return _CANCEL_SOFTMAX
    if name.endswith((".KPConv.bias", ".mlp.bias")):
        return _CANCEL_GN
    if name.startswith("backbone.decoder") and cfg.model.layout != "geotransformer":
        return "the reference's decoder (GMONet's layout decodes [transformer output | overlap]; freshly initialised)"
    return None


def import_state_dict(sd: Mapping[str, np.ndarray], preset: Config, *, layout: str = "geotransformer",
                      seed: int = 0, source: str = "state_dict") -> tuple[Config, dict, ImportReport]:
    """GeoTransformer ``state_dict`` -> (our Config, our params, report). See the module docstring."""
    from gmonet_jax.model import gmonet

    sd = {k: np.asarray(v) for k, v in sd.items()}
    cfg = config_from_state_dict(sd, preset, layout=layout, source=source)
    params = jax.tree.map(np.asarray, gmonet.init_params(jax.random.PRNGKey(seed), cfg.model))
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
    _check_div_term(sd, cfg, report)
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


def preset_from_meta(meta: Mapping[str, Any]) -> Config:
    """Our config for a reference folder's ``meta.json`` (backbone / geotransformer / model_cfg sections): the
    3DMatch preset for 4 stages, KITTI's for 5, with the fixture's voxel, radii, sigmas, groups, heads,
    neighbour limits, patch size and matching radius; widths are then read off the state_dict."""
    from gmonet_jax.config import get_config

    bb, gt = meta["backbone"], meta["geotransformer"]
    stages = int(bb["num_stages"])
    base = get_config("3dmatch" if stages == 4 else "kitti")
    mc = meta.get("model_cfg", {})
    data = base.data.replace(
        voxel_size=float(bb["init_voxel_size"]), num_stages=stages, base_radius=float(bb["base_radius"]),
        neighbor_limits=tuple(int(v) for v in meta["neighbor_limits"]),
        matching_radius=float(mc.get("ground_truth_matching_radius", base.data.matching_radius)),
        patch_k=int(mc.get("num_points_in_patch", base.data.patch_k)), point_limit=10**7, augment=False,
        voxelize_input=False)
    model = base.model.replace(
        num_stages=stages, kernel_size=int(bb["kernel_size"]), init_radius=float(bb["init_radius"]),
        init_sigma=float(bb["init_sigma"]), group_norm=int(bb["group_norm"]), input_dim=int(bb["input_dim"]),
        num_heads=int(gt["num_heads"]), sigma_d=float(gt["sigma_d"]), sigma_a=float(gt["sigma_a"]),
        angle_k=int(gt["angle_k"]), reduction_a=str(gt["reduction_a"]), blocks=tuple(gt["blocks"]),
        hidden_dim=int(gt["hidden_dim"]), output_dim=int(gt["output_dim"]),
        transformer_input_dim=int(gt["input_dim"]), init_dim=int(bb["init_dim"]), fine_dim=int(bb["output_dim"]),
        encoder_channels=tuple(int(bb["init_dim"]) * 2 ** (i + 1) for i in range(stages)))
    return base.replace(name=f"reference_{base.name}", data=data, model=model)


# ------------------------------------------------------------------------------------------ pyramid
def batch_from_stacked(inputs: Mapping[str, np.ndarray], num_stages: int, transform: np.ndarray | None = None):
    """The reference's stacked pyramid -> our ``Batch`` (one pair, no budget padding beyond the larger cloud).

    ``inputs``: ``points_i`` (N_i, 3) ref rows then src rows, ``lengths_i`` [n_ref, n_src], ``neighbors_i``,
    ``subsampling_i``, ``upsampling_i`` (indices into the stacked level they point at; shadow = its row count).
    Label fields are empty (zeros / no correspondences)."""
    from gmonet_jax.data.batch import Batch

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


def stacked_rows(x: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Our (2, N, ...) per-cloud rows -> the reference's stacked (n_ref + n_src, ...) order."""
    x = np.asarray(x)
    return np.concatenate([x[0, : lengths[0]], x[1, : lengths[1]]], axis=0)


# ------------------------------------------------------------------------------------------ coarse matching
def coarse_matching(ref_feats: np.ndarray, src_feats: np.ndarray, num_correspondences: int,
                    dual_normalization: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's eval-mode superpoint matching on L2-normalised features: scores
    ``exp(-|f_i - f_j|^2)``, optionally dual-normalised (``s / sum_j s * s / sum_i s``), the top
    ``num_correspondences`` entries. Returns (ref indices, src indices, scores), best first (float64)."""
    r, s = np.asarray(ref_feats, np.float64), np.asarray(src_feats, np.float64)
    d2 = np.maximum((r**2).sum(1)[:, None] + (s**2).sum(1)[None, :] - 2.0 * r @ s.T, 0.0)
    scores = np.exp(-d2)
    if dual_normalization:
        scores = (scores / scores.sum(1, keepdims=True)) * (scores / scores.sum(0, keepdims=True))
    k = min(num_correspondences, scores.size)
    flat = np.argpartition(-scores.ravel(), k - 1)[:k]
    flat = flat[np.argsort(-scores.ravel()[flat], kind="stable")]
    ri, si = np.unravel_index(flat, scores.shape)
    return ri, si, scores.ravel()[flat]


def reference_embedding(params: dict, points: np.ndarray, cfg, rows: int, state_dict=None) -> np.ndarray:
    """Rows ``0..rows-1`` of the geometric structure embedding as the reference computes it (with the
    projection biases our model omits, taken from ``state_dict`` when given)."""
    import jax.numpy as jnp

    from gmonet_jax.model import attention

    pts = jnp.asarray(points, jnp.float32)
    r = attention.geometric_embedding(params["transformer"]["embedding"], pts, jnp.asarray(len(points)),
                                      cfg.replace(embed_method="exact"))
    r = np.asarray(r[:rows])
    if state_dict is not None:
        for key in ("transformer.embedding.proj_d.bias", "transformer.embedding.proj_a.bias"):
            if key in state_dict:
                r = r + np.asarray(state_dict[key], np.float32)
    return r


__all__ = ["ImportReport", "batch_from_stacked", "coarse_matching", "config_from_state_dict", "import_state_dict",
           "preset_from_meta", "reference_embedding", "stacked_rows", "UNUSED_REASONS"]
