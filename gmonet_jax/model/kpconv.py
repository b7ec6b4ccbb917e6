"""KPConv building blocks as pure functions over explicit parameter dicts.

Kernel points, the rigid KPConv operator with linear influence (Thomas et al. 2019), masked GroupNorm over
both clouds of a pair, unary layers, the residual / strided block and the max-pool shortcut.

Conventions (see ``gmonet_jax.data.batch``): a neighbour index equal to or above the real count of the
support level is padding (the "shadow" index); validity is always computed from indices. Layers that see
both clouds take features ``(2, N, C)`` plus a validity mask ``(2, N)`` so GroupNorm statistics cover the
real points of both clouds together (as the reference does) and padded rows never touch real outputs.
Parameters are nested dicts of float32 arrays; every ``init_*`` returns one, every layer is
``layer(params, ...)``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Params = dict

LEAKY_SLOPE = 0.1
NORM_EPS = 1e-5
KERNEL_SHELL = 0.66  # outer kernel points sit at this fraction of the radius (KPConv's choice)


# --------------------------------------------------------------------------------------------- kernel points
@functools.lru_cache(maxsize=16)
def _kernel_points_unit(kernel_size: int, seed: int) -> np.ndarray:
    """(K, 3) float64 points in the unit ball: index 0 at the origin, the rest spread by repulsion.

    Deterministic: a fixed-seed projected gradient descent on the energy
    ``sum_{i<j} 1/|x_i - x_j| + sum_i 1/|x_i|`` (the origin point repels too), each point clipped to the
    unit ball; then a seeded random rotation and scaling of the shell to ``KERNEL_SHELL``. Cached in memory.
    """
    rng = np.random.default_rng(seed)
    m = kernel_size - 1
    x = rng.normal(size=(m, 3))
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * rng.uniform(0.5, 1.0, size=(m, 1))
    step = 0.05
    for _ in range(400):
        diff = x[:, None, :] - x[None, :, :]  # (m, m, 3)
        d = np.linalg.norm(diff, axis=-1) + np.eye(m)  # (m, m), diagonal guarded
        grad = -np.sum(diff / d[..., None] ** 3 * (1 - np.eye(m))[..., None], axis=1)  # (m, 3) dE/dx
        r = np.linalg.norm(x, axis=1, keepdims=True)
        grad -= x / r**3
        g = np.linalg.norm(grad, axis=1, keepdims=True)
        x = x - step * grad / np.maximum(g, 1e-12)  # normalised step
        r = np.linalg.norm(x, axis=1, keepdims=True)
        x = np.where(r > 1.0, x / r, x)
        step *= 0.99
    # seeded random rotation (QR of a Gaussian matrix, det fixed to +1)
    q, rr = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(rr))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    x = x @ q.T * KERNEL_SHELL
    return np.concatenate([np.zeros((1, 3)), x], axis=0)


def kernel_points(kernel_size: int, radius: float, seed: int = 0) -> np.ndarray:
    """(K, 3) float32 kernel points for a KPConv of ``radius`` ("center" disposition, not learned)."""
    return (_kernel_points_unit(kernel_size, seed) * radius).astype(np.float32)


# --------------------------------------------------------------------------------------------- init helpers
def _uniform(key, shape, fan_in):
    bound = 1.0 / np.sqrt(fan_in)
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def init_linear(key, cin: int, cout: int, bias: bool = True) -> Params:
    """PyTorch-style uniform(+-1/sqrt(cin)) linear layer: {'w': (cin, cout), 'b': (cout,)}."""
    kw, kb = jax.random.split(key)
    p = {"w": _uniform(kw, (cin, cout), cin)}
    if bias:
        p["b"] = _uniform(kb, (cout,), cin)
    return p


def linear(p: Params, x: jax.Array) -> jax.Array:
    """(..., cin) -> (..., cout)."""
    y = x @ p["w"]
    return y + p["b"] if "b" in p else y


def init_norm(c: int) -> Params:
    return {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}


def leaky_relu(x: jax.Array) -> jax.Array:
    return jnp.where(x >= 0, x, LEAKY_SLOPE * x)


# --------------------------------------------------------------------------------------------- normalisation
@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _standardize(x: jax.Array, m: jax.Array, axes: tuple[int, ...]) -> jax.Array:
    """(x - mean) / sqrt(var + eps) over ``axes`` with the statistics taken over entries where ``m`` = 1.

    ``m`` (0/1, broadcastable to ``x``, no gradient) weights the statistics; masked-out entries of the
    result are junk (callers mask them). A custom VJP with the closed-form backward
    dx = m rstd (g - mean(g) - xhat mean(g xhat)) (g already masked): two reductions instead of the ~8
    small reduce fusions autodiff emits per norm, which dominated the backward's XLA compile time.
    """
    return _standardize_fwd(x, m, axes)[0]


def _standardize_fwd(x, m, axes):
    count = jnp.sum(jnp.broadcast_to(m, x.shape), axis=axes, keepdims=True)
    count = jnp.where(count > 0, count, 1.0)
    mean = jnp.sum(x * m, axis=axes, keepdims=True) / count
    var = jnp.sum(jnp.square(x - mean) * m, axis=axes, keepdims=True) / count
    rstd = jax.lax.rsqrt(var + NORM_EPS)
    xhat = (x - mean) * rstd
    return xhat, (xhat, m, rstd, count)


def _standardize_bwd(axes, res, g):
    xhat, m, rstd, count = res
    g = g * m
    mg = jnp.sum(g, axis=axes, keepdims=True) / count
    mgx = jnp.sum(g * xhat, axis=axes, keepdims=True) / count
    return m * rstd * (g - mg - xhat * mgx), jnp.zeros_like(m)


_standardize.defvjp(_standardize_fwd, _standardize_bwd)


def group_norm(p: Params, x: jax.Array, mask: jax.Array, groups: int) -> jax.Array:
    """Masked GroupNorm over all real points of both clouds.

    Args:
      x: (2, N, C) features; mask: (2, N) bool real rows. Statistics per group over (real points, C/G).
    Returns (2, N, C); padded rows are 0.
    """
    c = x.shape[-1]
    if c % groups:
        raise ValueError(f"GroupNorm: {c} channels not divisible by {groups} groups")
    xg = x.reshape(x.shape[:-1] + (groups, c // groups))  # (2, N, G, C/G)
    m = mask[..., None, None].astype(x.dtype)  # (2, N, 1, 1)
    y = _standardize(xg, m, (0, 1, 3)).reshape(x.shape)  # (2, N, C)
    y = y * p["scale"] + p["bias"]
    return jnp.where(mask[..., None], y, 0.0)


def layer_norm(p: Params, x: jax.Array) -> jax.Array:
    """(..., C) -> (..., C) LayerNorm over the last axis."""
    return _standardize(x, jnp.ones((1,) * x.ndim, x.dtype), (x.ndim - 1,)) * p["scale"] + p["bias"]


# --------------------------------------------------------------------------------------------- KPConv
def gather_rows(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x (N, C), idx (M, K) -> (M, K, C); out-of-range (shadow) indices are clipped (mask them yourself)."""
    return jnp.take(x, idx, axis=0, mode="clip")


def kpconv(
    weights: jax.Array,
    kpoints: jax.Array,
    sigma: float,
    q_points: jax.Array,
    s_points: jax.Array,
    neighbors: jax.Array,
    s_length: jax.Array,
    s_feats: jax.Array,
    conventions: str = "masked",
) -> jax.Array:
    """Rigid KPConv with linear influence for one cloud.

    out_i = (1 / n_i) sum_k sum_{j in N(i)} max(0, 1 - |p_j - q_i - x_k| / sigma) f_j W_k,
    with n_i (at least 1) the number of valid neighbours (``conventions="masked"``, from indices) or, as
    GeoTransformer computes it, the number of neighbours whose input features sum to > 0 (``"reference"``;
    padding rows have zero features there, so they never count).

    Args:
      weights: (K, Cin, Cout); kpoints: (K, 3) kernel points (already scaled by the radius).
      q_points: (M, 3) queries; s_points: (N, 3) support; neighbors: (M, H) int indices into the support
        (entries >= s_length are padding); s_length: () int real support count; s_feats: (N, Cin).
    Returns (M, Cout).
    """
    infl = kernel_influence(kpoints, sigma, q_points, s_points, neighbors, s_length)
    return kpconv_from_influence(weights, infl, neighbors, s_length, s_feats, conventions)


def kernel_influence(kpoints: jax.Array, sigma: float, q_points: jax.Array, s_points: jax.Array,
                     neighbors: jax.Array, s_length: jax.Array) -> jax.Array:
    """(M, H, K) linear influences max(0, 1 - |p_j - q_i - x_k| / sigma) of each query's neighbours on the
    kernel points, 0 for padding neighbours (arguments as in :func:`kpconv`). Geometry only: layers of one
    level with the same kernel share it (:func:`kpconv_from_influence`)."""
    valid = neighbors < s_length  # (M, H)
    nb_pts = gather_rows(s_points, neighbors) - q_points[:, None, :]  # (M, H, 3)
    # the squared distance as three (M, H, K) terms, one elementwise loop: XLA's CPU backend reduces a minor
    # axis of 3 of an (M, H, K, 3) array poorly (docs/benchmarks.md, "Where the train step goes")
    sq = sum(jnp.square(nb_pts[..., i : i + 1] - kpoints[:, i]) for i in range(3))  # (M, H, K)
    return jnp.maximum(1.0 - jnp.sqrt(sq) / sigma, 0.0) * valid[..., None]


def kpconv_from_influence(weights: jax.Array, infl: jax.Array, neighbors: jax.Array, s_length: jax.Array,
                          s_feats: jax.Array, conventions: str = "masked") -> jax.Array:
    """:func:`kpconv` on precomputed influences ``infl`` (M, H, K) (:func:`kernel_influence`)."""
    valid = neighbors < s_length  # (M, H)
    nb_feats = gather_rows(s_feats, neighbors)  # (M, H, Cin)
    # Cheapest order: contract the neighbours first (M H K Cin), then one (K Cin, Cout) matmul.
    wf = jnp.einsum("mhk,mhc->mkc", infl, nb_feats)  # (M, K, Cin)
    m, k, cin = wf.shape
    out = wf.reshape(m, k * cin) @ weights.reshape(k * cin, -1)  # (M, Cout)
    counted = valid if conventions == "masked" else valid & (jnp.sum(nb_feats, axis=-1) > 0)  # (M, H)
    count = jnp.maximum(jnp.sum(counted, axis=-1), 1).astype(out.dtype)  # (M,)
    return out / count[:, None]


def max_pool(s_feats: jax.Array, neighbors: jax.Array, s_length: jax.Array, conventions: str = "masked"
             ) -> jax.Array:
    """Max over valid neighbours: s_feats (N, C), neighbors (M, H) -> (M, C); rows with none valid -> 0.

    ``conventions="reference"``: a row with any padding neighbour also takes the max with 0 (GeoTransformer pads
    the support with a zero row and maxes over all H columns)."""
    return _max_pool(s_feats, neighbors, s_length, conventions == "reference", s_feats.shape[0])


def _max_pool_winners(s_feats, neighbors, s_length, zero_pad: bool):
    """(M, C) max, (M, C) support row it came from (the first on a tie; s_feats rows = "a padding column won",
    which only ``zero_pad`` allows), (M,) rows with a valid neighbour."""
    valid = neighbors < s_length  # (M, H)
    nb = gather_rows(s_feats, neighbors)  # (M, H, C)
    pad = 0.0 if zero_pad else jnp.finfo(nb.dtype).min
    nb = jnp.where(valid[..., None], nb, pad)
    col = jnp.argmax(nb, axis=1)  # (M, C)
    out = jnp.take_along_axis(nb, col[:, None, :], axis=1)[:, 0]
    row = jnp.take_along_axis(jnp.where(valid, neighbors, s_feats.shape[0]), col, axis=1)  # (M, C)
    return out, row, jnp.any(valid, axis=1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _max_pool(s_feats, neighbors, s_length, zero_pad: bool, n: int):
    out, _, any_valid = _max_pool_winners(s_feats, neighbors, s_length, zero_pad)
    return jnp.where(any_valid[:, None], out, 0.0)


def _max_pool_fwd(s_feats, neighbors, s_length, zero_pad, n):
    out, row, any_valid = _max_pool_winners(s_feats, neighbors, s_length, zero_pad)
    return jnp.where(any_valid[:, None], out, 0.0), (row, any_valid, neighbors, s_length)


def _max_pool_bwd(zero_pad, n, res, g):
    # the gradient of each (row, channel) goes to the support row that won it: an (M, C) scatter instead of the
    # autodiff of a max over the gathered (M, H, C) features (several tensors of that size in the backward)
    row, any_valid, neighbors, s_length = res
    g = jnp.where(any_valid[:, None], g, 0.0)
    channel = jnp.broadcast_to(jnp.arange(g.shape[1]), g.shape)
    grad = jnp.zeros((n, g.shape[1]), g.dtype).at[row, channel].add(g, mode="drop")  # row n: padding won
    return grad, np.zeros(neighbors.shape, jax.dtypes.float0), np.zeros(np.shape(s_length), jax.dtypes.float0)


_max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


# --------------------------------------------------------------------------------------------- blocks
def _bias_survives_norm(cout: int, groups: int | None) -> bool:
    """A per-channel bias right before GroupNorm with one channel per group cancels exactly: omit it."""
    return groups is None or cout // groups > 1


def init_unary(key, cin: int, cout: int, groups: int | None) -> Params:
    """Linear (+ GroupNorm when ``groups`` is not None)."""
    p = {"linear": init_linear(key, cin, cout, bias=_bias_survives_norm(cout, groups))}
    if groups is not None:
        p["norm"] = init_norm(cout)
    return p


def unary(p: Params, x: jax.Array, mask: jax.Array, groups: int, relu: bool = True) -> jax.Array:
    """Linear (+ GroupNorm) (+ LeakyReLU): (2, N, Cin) -> (2, N, Cout); padded rows 0."""
    y = linear(p["linear"], x)
    if "norm" in p:
        y = group_norm(p["norm"], y, mask, groups)
    if relu:
        y = leaky_relu(y)
    return jnp.where(mask[..., None], y, 0.0)


def init_kpconv(key, kernel_size: int, cin: int, cout: int, groups: int) -> Params:
    """{'w': (K, Cin, Cout) uniform(+-1/sqrt(K Cin)), 'b': (Cout,) zeros unless GroupNorm cancels it}."""
    p = {"w": _uniform(key, (kernel_size, cin, cout), kernel_size * cin)}
    if _bias_survives_norm(cout, groups):
        p["b"] = jnp.zeros((cout,), jnp.float32)
    return p


def init_conv_block(key, kernel_size: int, cin: int, cout: int, groups: int) -> Params:
    """KPConv -> GroupNorm -> LeakyReLU (the first layer on the raw input)."""
    return {"kpconv": init_kpconv(key, kernel_size, cin, cout, groups), "norm": init_norm(cout)}


def init_residual_block(key, kernel_size: int, cin: int, cout: int, groups: int) -> Params:
    """Bottleneck residual block: unary(cin->cout/4) -> KPConv -> GN -> LReLU -> unary(->cout, no act)."""
    mid = cout // 4
    k1, k2, k3, k4 = jax.random.split(key, 4)
    p = {
        "kpconv": init_kpconv(k2, kernel_size, mid, mid, groups),
        "norm": init_norm(mid),
        "unary2": init_unary(k3, mid, cout, groups),
    }
    if cin != mid:
        p["unary1"] = init_unary(k1, cin, mid, groups)
    if cin != cout:
        p["shortcut"] = init_unary(k4, cin, cout, groups)
    return p


class Kernel(NamedTuple):
    """One KPConv layer's kernel: points (K, 3) at its radius, and the influence distance sigma."""

    points: jax.Array
    sigma: float


class Neighbourhood(NamedTuple):
    """One convolution's geometry, both clouds stacked on the leading axis: queries (M rows), support (N rows)
    and the query -> support neighbour indices (index N = the support's shadow row). For a non-strided layer the
    queries are the support (M = N)."""

    q_points: jax.Array  # (2, M, 3)
    s_points: jax.Array  # (2, N, 3)
    neighbors: jax.Array  # (2, M, H) int32
    s_lengths: jax.Array  # (2,) real support rows
    s_mask: jax.Array  # (2, N) bool
    q_mask: jax.Array  # (2, M) bool


def influences(kernel: Kernel, hood: Neighbourhood) -> jax.Array:
    """(2, M, H, K) :func:`kernel_influence` of both clouds of ``hood`` for ``kernel``."""
    return jax.vmap(kernel_influence, in_axes=(None, None, 0, 0, 0, 0))(
        kernel.points, kernel.sigma, hood.q_points, hood.s_points, hood.neighbors, hood.s_lengths)


def _kpconv2(p, infl: jax.Array, hood: Neighbourhood, feats, conventions="masked"):
    """KPConv (+ bias) vmapped over the cloud axis: (2, N, C) support features -> (2, M, Cout); ``infl``: the
    layer's kernel :func:`influences` on ``hood`` (2, M, H, K)."""
    # No rematerialisation: the backward needs the influences (an input, shared by the level's layers) and the
    # contracted (M, K, Cin) features, not the (M, H, Cin) gathered ones; recomputing the contraction cost time
    # and saved no peak memory (compiled temp size of the encoder's gradient equal with and without)
    f = lambda w, a, nb, sl, x: kpconv_from_influence(w, a, nb, sl, x, conventions)
    y = jax.vmap(f, in_axes=(None, 0, 0, 0, 0))(p["w"], infl, hood.neighbors, hood.s_lengths, feats)
    return y + p["b"] if "b" in p else y


def conv_block(p, infl: jax.Array, groups, hood: Neighbourhood, feats, conventions="masked"):
    """(2, N, Cin) support features -> (2, M, Cout) query features (KPConv + GN + LeakyReLU); ``infl`` as in
    :func:`_kpconv2`."""
    y = _kpconv2(p["kpconv"], infl, hood, feats, conventions)
    return leaky_relu(group_norm(p["norm"], y, hood.q_mask, groups))


def residual_block(p, infl: jax.Array, groups, hood: Neighbourhood, feats, strided: bool, conventions="masked"):
    """Residual block: (2, N, Cin) support features -> (2, M, Cout), padded rows 0; ``strided`` uses max-pooled
    support features as the shortcut; ``infl`` as in :func:`_kpconv2`."""
    s_mask, q_mask = hood.s_mask, hood.q_mask
    x = unary(p["unary1"], feats, s_mask, groups) if "unary1" in p else feats  # (2, N, mid)
    x = _kpconv2(p["kpconv"], infl, hood, x, conventions)  # (2, M, mid)
    x = leaky_relu(group_norm(p["norm"], x, q_mask, groups))
    x = unary(p["unary2"], x, q_mask, groups, relu=False)  # (2, M, Cout)
    if strided:
        pool = functools.partial(max_pool, conventions=conventions)
        sc = jax.vmap(pool)(feats, hood.neighbors, hood.s_lengths)  # (2, M, Cin)
    else:
        sc = feats
    if "shortcut" in p:
        sc = unary(p["shortcut"], sc, q_mask, groups, relu=False)
    return jnp.where(q_mask[..., None], leaky_relu(x + sc), 0.0)
