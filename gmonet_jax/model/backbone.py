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


def encoder(params: dict, batch, cfg: ModelConfig) -> list[jax.Array]:
    """Pyramid -> per-level features [(2, N_l, ch[l])] for l = 0..num_stages-1 (padded rows 0)."""
    if batch.num_levels != cfg.num_stages:
        raise ValueError(f"batch has {batch.num_levels} levels, model expects num_stages={cfg.num_stages}")
    masks = level_masks(batch)
    pts = batch.points
    feats = jnp.where(masks[0][..., None], jnp.ones(pts[0].shape[:2] + (cfg.input_dim,), jnp.float32), 0.0)
    outs = []
    for name, _, _, s, strided in _stage_layers(cfg):
        # a strided block at stage s convolves with the previous stage's radius on the subsampling indices
        r_stage = s - 1 if strided else s
        radius = cfg.init_radius * 2.0**r_stage
        sigma = cfg.init_sigma * 2.0**r_stage
        kpts = jnp.asarray(kp.kernel_points(cfg.kernel_size, radius, cfg.kernel_seed))
        src = s - 1 if strided else s  # support level
        nb = batch.subsampling[s - 1] if strided else batch.neighbors[s]
        q, sp, sl, sm, qm = pts[s], pts[src], batch.lengths[:, src], masks[src], masks[s]
        if name == "conv0":
            feats = kp.conv_block(params[name], kpts, sigma, cfg.group_norm, q, sp, nb, sl, qm, feats)
        else:
            feats = kp.residual_block(params[name], kpts, sigma, cfg.group_norm, q, sp, nb, sl, sm, qm, feats,
                                      strided)
        if name in ("res0_1", f"res{s}_2"):  # last block of the stage
            outs.append(feats)
    return outs


def init_decoder(key, cfg: ModelConfig, coarse_dim: int) -> dict:
    """Decoder from ``coarse_dim`` superpoint features to fine_dim + 1 channels at ``fine_level``."""
    ch = cfg.encoder_channels
    params = {}
    cin = coarse_dim
    levels = list(range(cfg.num_stages - 2, cfg.fine_level - 1, -1))
    keys = jax.random.split(key, len(levels))
    for k, l in zip(keys, levels, strict=True):
        if l > cfg.fine_level:
            params[f"dec{l}"] = kp.init_unary(k, cin + ch[l], ch[l], cfg.group_norm)
            cin = ch[l]
        else:
            params[f"dec{l}"] = kp.init_unary(k, cin + ch[l], cfg.fine_dim + 1, None)
    return params


def nearest_upsample(x: jax.Array, upsampling: jax.Array, c_length: jax.Array) -> jax.Array:
    """x (Nc, C) coarse features, upsampling (Nf, K_up) (column 0 nearest) -> (Nf, C); shadow -> 0."""
    idx = upsampling[:, 0]  # (Nf,)
    y = jnp.take(x, idx, axis=0, mode="clip")
    return jnp.where((idx < c_length)[:, None], y, 0.0)


def decoder(params: dict, coarse: jax.Array, skips: list[jax.Array], batch, cfg: ModelConfig) -> jax.Array:
    """(2, Nc, coarse_dim) -> (2, Nf, fine_dim + 1) at ``fine_level`` (padded rows 0)."""
    masks = level_masks(batch)
    x = coarse
    for l in range(cfg.num_stages - 2, cfg.fine_level - 1, -1):
        x = jax.vmap(nearest_upsample)(x, batch.upsampling[l], batch.lengths[:, l + 1])  # (2, N_l, C)
        x = jnp.concatenate([x, skips[l]], axis=-1)
        x = kp.unary(params[f"dec{l}"], x, masks[l], cfg.group_norm, relu=l > cfg.fine_level)
    return x
