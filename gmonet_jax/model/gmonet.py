"""The GMONet feature network: KPConv encoder -> geometric transformer -> overlap heads -> decoder.

``init(key, batch, config) -> params`` and ``apply(params, batch, config) -> Outputs`` are pure functions of
a params pytree (nested dicts of float32 arrays) and one pair's ``Batch``; ``config`` is a static
``ModelConfig``. Batch pairs with ``jax.vmap(apply, in_axes=(None, 0, None))``.

Data flow (paper Sec. III-B, III-C, III-E): encoder features at the last level (superpoints) -> transformer
(in_proj, self/cross blocks, out_proj) -> coarse features; a linear head gives the coarse overlap logit O^P,
O^Q; [coarse features | sigmoid(O)] is the decoder input, which upsamples with encoder skips to the fine
level and outputs fine features + a fine overlap logit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gmonet_jax.config import ModelConfig
from gmonet_jax.model import attention, backbone
from gmonet_jax.model import kpconv as kp


class Outputs(NamedTuple):
    """Network outputs for one pair (cloud axis 0 = ref, 1 = src; add a leading B under vmap).

    Nf = point budget of level ``fine_level``; Nc = budget of the last level; Df = ``fine_dim``;
    D = ``output_dim``. Padded rows (mask False) are 0 for features, points and logits and 0.5 for overlaps.

    fine_points:           (2, Nf, 3) float32 fine-level points (from the batch).
    fine_feats:            (2, Nf, Df) float32, L2-normalised per point.
    fine_overlap_logits:   (2, Nf) float32.
    fine_overlap:          (2, Nf) float32 sigmoid of the logits.
    fine_mask:             (2, Nf) bool real fine points.
    fine_norms:            (2, Nf) float32 the fine features' norms before the normalisation (the reference
                           layout's fine matching reads the raw features, ``fine_feats * fine_norms[..., None]``).
    coarse_points:         (2, Nc, 3) float32 superpoints.
    coarse_feats:          (2, Nc, D) float32, L2-normalised.
    coarse_overlap_logits: (2, Nc) float32.
    coarse_overlap:        (2, Nc) float32 sigmoid.
    coarse_mask:           (2, Nc) bool real superpoints.
    """

    fine_points: jax.Array
    fine_feats: jax.Array
    fine_overlap_logits: jax.Array
    fine_overlap: jax.Array
    fine_mask: jax.Array
    fine_norms: jax.Array
    coarse_points: jax.Array
    coarse_feats: jax.Array
    coarse_overlap_logits: jax.Array
    coarse_overlap: jax.Array
    coarse_mask: jax.Array


def l2_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    """x / |x| with a guarded norm (zero rows stay zero, gradients finite)."""
    sq = jnp.sum(jnp.square(x), axis=axis, keepdims=True)
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, x * jax.lax.rsqrt(safe), 0.0)


def _check(batch, cfg: ModelConfig) -> None:
    if batch.num_levels != cfg.num_stages:
        raise ValueError(f"batch has {batch.num_levels} levels, config expects num_stages={cfg.num_stages}")
    if not 0 <= cfg.fine_level < cfg.num_stages - 1:
        raise ValueError(f"fine_level {cfg.fine_level} must be in [0, num_stages - 1)")
    if cfg.encoder_channels[-1] != cfg.transformer_input_dim:
        raise ValueError(f"transformer_input_dim {cfg.transformer_input_dim} != last encoder channels "
                         f"{cfg.encoder_channels[-1]}")
    if batch.points[0].ndim != 3 or batch.points[0].shape[0] != 2:
        raise ValueError(f"expected one pair with points[0] of shape (2, N, 3), got {batch.points[0].shape}; "
                         "vmap apply over the pair axis")


def init(key: jax.Array, batch, config: ModelConfig) -> dict:
    """Parameters for ``config`` (``batch`` is used only for validation; shapes come from the config)."""
    _check(batch, config)
    return init_params(key, config)


def init_params(key: jax.Array, config: ModelConfig) -> dict:
    """Parameters for ``config`` without a batch (the same pytree ``init`` returns)."""
    ke, kt, ko, kd = jax.random.split(key, 4)
    params = {
        "encoder": backbone.init_encoder(ke, config),
        "transformer": attention.init_transformer(kt, config),
        "coarse_overlap": kp.init_linear(ko, config.output_dim, 1),
        "decoder": backbone.init_decoder(kd, config),
    }
    if config.layout == "geotransformer":  # the reference's layout has no overlap heads
        del params["coarse_overlap"]
    return params


def param_count(params_or_config) -> int:
    """Total number of scalars in a params pytree, or of the network a ``ModelConfig`` describes."""
    if isinstance(params_or_config, ModelConfig):
        params_or_config = jax.eval_shape(lambda: init_params(jax.random.key(0), params_or_config))
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params_or_config)))


def decoder_input(params: dict, coarse: jax.Array, skips: list[jax.Array], coarse_mask: jax.Array,
                  cfg: ModelConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(decoder input, coarse overlap logits (2, Nc), coarse overlap scores (2, Nc)) from the transformer output
    ``coarse`` (2, Nc, D): GMONet's layout decodes [coarse | sigmoid(coarse overlap)] (D + 1 channels); the
    reference's decodes the backbone's coarse features ``skips[-1]`` and has no overlap head (logits 0, scores
    1 on real superpoints)."""
    if cfg.layout == "geotransformer":
        return (skips[-1], jnp.zeros(coarse_mask.shape, jnp.float32), coarse_mask.astype(jnp.float32))
    c_logit = jnp.where(coarse_mask, kp.linear(params["coarse_overlap"], coarse)[..., 0], 0.0)  # (2, Nc)
    c_score = jax.nn.sigmoid(c_logit)
    dec_in = jnp.concatenate([coarse, jnp.where(coarse_mask, c_score, 0.0)[..., None]], axis=-1)  # (2, Nc, D + 1)
    return dec_in, c_logit, c_score


def apply(params: dict, batch, config: ModelConfig, taps: dict | None = None) -> Outputs:
    """Forward pass for one pair; pure, deterministic, jit-able with ``config`` static.

    ``config.layout == "geotransformer"`` (the reference's layout): the decoder reads the backbone's coarse
    features, there are no overlap heads, and the overlap logits are 0 with overlap scores 1 (uniform).
    ``taps``: when a dict, the encoder layers' (``conv0``, ``res*``), decoder levels' (``dec*``) and the
    transformer's un-normalised output (``transformer``) are stored in it (comparisons; eager use)."""
    _check(batch, config)
    cfg = config
    cl = cfg.num_stages - 1
    skips = backbone.encoder(params["encoder"], batch, cfg, taps)  # [(2, N_l, ch[l])]
    coarse = attention.transformer(params["transformer"], batch.points[cl], skips[cl], batch.lengths[:, cl], cfg)
    if taps is not None:
        taps["transformer"] = coarse
    return decode(params, batch, coarse, skips, cfg, taps)


def decode(params: dict, batch, coarse: jax.Array, skips: list[jax.Array], config: ModelConfig,
           taps: dict | None = None) -> Outputs:
    """:func:`apply` after the transformer: the overlap heads and the decoder on the transformer's output
    ``coarse`` (2, Nc, D) and the encoder's ``skips``."""
    cfg = config
    fl, cl = cfg.fine_level, cfg.num_stages - 1
    masks = backbone.level_masks(batch)
    c_mask, f_mask = masks[cl], masks[fl]
    dec_in, c_logit, c_score = decoder_input(params, coarse, skips, c_mask, cfg)
    fine = backbone.decoder(params["decoder"], dec_in, skips, batch, cfg, taps)  # (2, Nf, out)
    if cfg.layout == "geotransformer":
        f_logit, f_score = jnp.zeros(f_mask.shape, jnp.float32), f_mask.astype(jnp.float32)
        fine_feats = fine
    else:
        f_logit = jnp.where(f_mask, fine[..., -1], 0.0)  # (2, Nf)
        f_score = jax.nn.sigmoid(f_logit)
        fine_feats = fine[..., :-1]
    return Outputs(
        fine_points=batch.points[fl],
        fine_feats=l2_normalize(fine_feats),
        fine_overlap_logits=f_logit,
        fine_overlap=f_score,
        fine_mask=f_mask,
        fine_norms=jnp.linalg.norm(fine_feats, axis=-1),
        coarse_points=batch.points[cl],
        coarse_feats=l2_normalize(coarse),
        coarse_overlap_logits=c_logit,
        coarse_overlap=c_score,
        coarse_mask=c_mask,
    )
