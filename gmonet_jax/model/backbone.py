"""KPConv encoder over the pyramid and the upsampling decoder (paper Sec. III-B, III-E).

Encoder (reference layout): stage 0 = ConvBlock(input -> init_dim) + Residual(init_dim -> ch[0]);
stage s >= 1 = strided Residual(ch[s-1] -> ch[s-1]) on the subsampling indices with the previous stage's
radius, then Residual(ch[s-1] -> ch[s]) and Residual(ch[s] -> ch[s]). Radius and sigma double per stage.

Decoder: starts from the superpoint features handed in by the caller (GMONet: transformer output
concatenated with the coarse overlap score), nearest-upsamples level by level, concatenates the encoder
skip, and applies Unary(GN + LeakyReLU) -> ch[l] at levels above the fine level and a last linear layer
-> fine_dim + 1 at the fine level (fine features and the fine overlap logit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.config import ModelConfig
from gmonet_jax.model import kpconv as kp


def level_masks(batch) -> list[jax.Array]:
    """Per level (2, N_l) bool masks of real rows (from ``lengths``)."""
    return [jnp.arange(p.shape[1])[None, :] < batch.lengths[:, l : l + 1] for l, p in enumerate(batch.points)]


def _stage_layers(cfg: ModelConfig):
    """[(name, cin, cout, stage, strided)] for the encoder, in order."""
    ch = cfg.encoder_channels
    layers = [("conv0", cfg.input_dim, cfg.init_dim, 0, False), ("res0_1", cfg.init_dim, ch[0], 0, False)]
    for s in range(1, cfg.num_stages):
        layers += [
            (f"res{s}_0", ch[s - 1], ch[s - 1], s, True),
            (f"res{s}_1", ch[s - 1], ch[s], s, False),
            (f"res{s}_2", ch[s], ch[s], s, False),
        ]
    return layers


def reference_block_name(name: str) -> str:
    """Our encoder layer name -> GeoTransformer's block name: conv0 -> encoder1_1, res{s}_{b} ->
    encoder{s+1}_{b+1} (res0_1 -> encoder1_2; res{s}_0 are the strided blocks encoder{s+1}_1)."""
    if name == "conv0":
        return "encoder1_1"
    stage, block = name[3:].split("_")
    return f"encoder{int(stage) + 1}_{int(block) + 1}"


def layer_names(cfg: ModelConfig) -> list[str]:
    """The encoder's layer names in order (the order of ``ModelConfig.kernel_points``)."""
    return [name for name, *_ in _stage_layers(cfg)]


def layer_kernel_points(cfg: ModelConfig, index: int, radius: float) -> np.ndarray:
    """(K, 3) float32 kernel points of encoder layer ``index``: the configured (imported) ones, else generated
    (a constant of the traced network)."""
    if cfg.kernel_points:
        return np.asarray(cfg.kernel_points[index], np.float32)
    return kp.kernel_points(cfg.kernel_size, radius, cfg.kernel_seed)


def init_encoder(key, cfg: ModelConfig) -> dict:
    if len(cfg.encoder_channels) != cfg.num_stages:
        raise ValueError(f"encoder_channels {cfg.encoder_channels} must have num_stages={cfg.num_stages} entries")
    layers = _stage_layers(cfg)
    keys = jax.random.split(key, len(layers))
    params = {}
    for k, (name, cin, cout, _, _) in zip(keys, layers, strict=True):
        if name == "conv0":
            params[name] = kp.init_conv_block(k, cfg.kernel_size, cin, cout, cfg.group_norm)
        else:
            params[name] = kp.init_residual_block(k, cfg.kernel_size, cin, cout, cfg.group_norm)
    return params


def encoder(params: dict, batch, cfg: ModelConfig, taps: dict | None = None) -> list[jax.Array]:
    """Pyramid -> per-level features [(2, N_l, ch[l])] for l = 0..num_stages-1 (padded rows 0).

    ``taps``: when a dict, every layer's output is stored in it under the layer's name (comparisons)."""
    if batch.num_levels != cfg.num_stages:
        raise ValueError(f"batch has {batch.num_levels} levels, model expects num_stages={cfg.num_stages}")
    masks = level_masks(batch)
    pts = batch.points
    feats = jnp.where(masks[0][..., None], jnp.ones(pts[0].shape[:2] + (cfg.input_dim,), jnp.float32), 0.0)
    outs = []
    shared = {}  # the layers of a level with the same kernel share its influences (kp.influences)
    for index, (name, _, _, s, strided) in enumerate(_stage_layers(cfg)):
        # a strided block at stage s convolves with the previous stage's radius on the subsampling indices
        r_stage = s - 1 if strided else s
        radius = cfg.init_radius * 2.0**r_stage
        sigma = cfg.init_sigma * 2.0**r_stage
        kpts = layer_kernel_points(cfg, index, radius)
        src = s - 1 if strided else s  # support level
        nb = batch.subsampling[s - 1] if strided else batch.neighbors[s]
        hood = kp.Neighbourhood(q_points=pts[s], s_points=pts[src], neighbors=nb, s_lengths=batch.lengths[:, src],
                                s_mask=masks[src], q_mask=masks[s])
        key = (s, strided, sigma, kpts.tobytes())
        if key not in shared:
            shared[key] = kp.influences(kp.Kernel(kpts, sigma), hood)
        if name == "conv0":
            feats = kp.conv_block(params[name], shared[key], cfg.group_norm, hood, feats, cfg.conventions)
        else:
            feats = kp.residual_block(params[name], shared[key], cfg.group_norm, hood, feats, strided,
                                      cfg.conventions)
        if taps is not None:
            taps[name] = feats
        if name in ("res0_1", f"res{s}_2"):  # last block of the stage
            outs.append(feats)
    return outs


def decoder_dims(cfg: ModelConfig) -> tuple[int, int]:
    """(input channels, output channels) of the decoder for ``cfg.layout``: GMONet's decoder reads the
    transformer output + the coarse overlap score and writes fine features + a fine overlap logit; the
    reference's reads the backbone's coarse features and writes fine features only."""
    if cfg.layout == "geotransformer":
        return cfg.encoder_channels[-1], cfg.fine_dim
    return cfg.output_dim + 1, cfg.fine_dim + 1


def init_decoder(key, cfg: ModelConfig) -> dict:
    """Decoder from the layout's superpoint features to its output channels at ``fine_level``
    (:func:`decoder_dims`)."""
    ch = cfg.encoder_channels
    params = {}
    cin, cout = decoder_dims(cfg)
    levels = list(range(cfg.num_stages - 2, cfg.fine_level - 1, -1))
    keys = jax.random.split(key, len(levels))
    for k, l in zip(keys, levels, strict=True):
        if l > cfg.fine_level:
            params[f"dec{l}"] = kp.init_unary(k, cin + ch[l], ch[l], cfg.group_norm)
            cin = ch[l]
        else:
            params[f"dec{l}"] = kp.init_unary(k, cin + ch[l], cout, None)
    return params


def nearest_upsample(x: jax.Array, upsampling: jax.Array, c_length: jax.Array) -> jax.Array:
    """x (Nc, C) coarse features, upsampling (Nf, K_up) (column 0 nearest) -> (Nf, C); shadow -> 0."""
    idx = upsampling[:, 0]  # (Nf,)
    y = jnp.take(x, idx, axis=0, mode="clip")
    return jnp.where((idx < c_length)[:, None], y, 0.0)


def decoder_layer(params: dict, x: jax.Array, skip: jax.Array, batch, level: int, cfg: ModelConfig,
                  relu: bool) -> jax.Array:
    """One decoder step: (2, N_{l+1}, C) -> nearest upsampling to level ``level``, concat the encoder skip
    (2, N_l, C_skip), unary (GN + LeakyReLU when ``relu``; the last layer is linear) -> (2, N_l, out)."""
    x = jax.vmap(nearest_upsample)(x, batch.upsampling[level], batch.lengths[:, level + 1])  # (2, N_l, C)
    x = jnp.concatenate([x, skip], axis=-1)
    return kp.unary(params, x, level_masks(batch)[level], cfg.group_norm, relu=relu)


def decoder(params: dict, coarse: jax.Array, skips: list[jax.Array], batch, cfg: ModelConfig,
            taps: dict | None = None) -> jax.Array:
    """(2, Nc, coarse_dim) -> (2, Nf, out) at ``fine_level`` (padded rows 0; out from :func:`decoder_dims`).
    ``taps``: when a dict, each level's output is stored under ``dec{l}``."""
    x = coarse
    for l in range(cfg.num_stages - 2, cfg.fine_level - 1, -1):
        x = decoder_layer(params[f"dec{l}"], x, skips[l], batch, l, cfg, relu=l > cfg.fine_level)
        if taps is not None:
            taps[f"dec{l}"] = x
    return x
