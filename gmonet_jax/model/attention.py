"""Geometric structure embedding and the geometric self/cross attention stack (paper Sec. III-B, Eqs. 1-5).

Per cloud of superpoints (N, 3) with ``length`` real rows:

* embedding r_ij = sin(delta_ij / sigma_d) W^D + max_x sin(rho^x_ij / sigma_a) W^A    (Eq. 1)
  with delta_ij = |p_j - p_i|, rho^x_ij = angle(p_x - p_i, p_j - p_i) in degrees for the k nearest real
  neighbours x of p_i (itself excluded), ``sin`` the interleaved sin/cos sinusoidal embedding;
* self-attention a_ij = softmax_j((x_i W^q)(x_j W^k + r_ij W^g)^T / sqrt(d_head))     (Eqs. 2-3)
  evaluated as q_i.k_j + (W^g_h q_ih).r_ij per head, so the (N, N, D) tensor r W^g is never formed; with the
  default Chebyshev method not even r is stored: the score term is computed tile by tile over the tiles that
  hold real superpoints (``geometric_scores``, custom VJP), memory O(heads N^2);
* cross-attention on the other cloud's features (Eqs. 4-5); the source attends to the updated reference.

Each attention layer: projection -> residual -> LayerNorm -> ReLU feed-forward (D -> 2D -> D) -> residual ->
LayerNorm (post-norm, no dropout). Padded keys are masked with ``finfo.min`` before the softmax.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.config import ModelConfig
from gmonet_jax.model import kpconv as kp


def sinusoid(x: jax.Array, dim: int) -> jax.Array:
    """(...,) -> (..., dim): [sin(w_0 x), cos(w_0 x), sin(w_1 x), ...] with w_i = 10000^(-2i/dim)."""
    if dim % 2:
        raise ValueError(f"sinusoidal embedding needs an even dim, got {dim}")
    freqs = jnp.exp(jnp.arange(0, dim, 2, dtype=jnp.float32) * (-math.log(10000.0) / dim))  # (dim/2,)
    ang = x[..., None] * freqs  # (..., dim/2)
    return jnp.stack([jnp.sin(ang), jnp.cos(ang)], axis=-1).reshape(x.shape + (dim,))


def geometry_indices(points: jax.Array, length: jax.Array, cfg: ModelConfig):
    """Distance and triplet-angle indices for one cloud (no gradient; geometry only).

    Args: points (N, 3); length () real count.
    Returns d_idx (N, N) = delta_ij / sigma_d, a_idx (N, N, k) = rho^x_ij (degrees) / sigma_a,
      a_valid (N, k) bool (the x-th neighbour of i exists).
    """
    points = jax.lax.stop_gradient(points)
    n = points.shape[0]
    k = cfg.angle_k
    valid = jnp.arange(n) < length  # (N,)
    # coordinates one by one (3 arrays (N, N) of p_j - p_i): XLA's CPU backend reduces a minor axis of 3 poorly
    dx, dy, dz = (points[None, :, i] - points[:, None, i] for i in range(3))
    if cfg.conventions == "reference":  # GeoTransformer's |p_i|^2 - 2 p_i.p_j + |p_j|^2 (diagonal not exactly 0)
        n2 = jnp.sum(jnp.square(points), axis=-1)
        sq = jnp.maximum(n2[:, None] - 2.0 * points @ points.T + n2[None, :], 0.0)
    else:
        sq = dx * dx + dy * dy + dz * dz  # (N, N)
    d_idx = jnp.sqrt(jnp.maximum(sq, 0.0)) / cfg.sigma_d  # (N, N)
    # k nearest real neighbours of each anchor, itself excluded
    cand = valid[None, :] & ~jnp.eye(n, dtype=bool)  # (N, N)
    neg = jnp.where(cand, -sq, -jnp.inf)
    kk = min(k, n)
    top, knn = jax.lax.top_k(neg, kk)  # (N, k)
    a_valid = jnp.isfinite(top)  # (N, k)
    ref_vec = jnp.take(points, knn, axis=0) - points[:, None, :]  # (N, k, 3) p_x - p_i
    rx, ry, rz = (ref_vec[:, None, :, i] for i in range(3))  # (N, 1, k)
    dx, dy, dz = dx[..., None], dy[..., None], dz[..., None]  # (N, N, 1)
    cx, cy, cz = ry * dz - rz * dy, rz * dx - rx * dz, rx * dy - ry * dx  # (N, N, k) ref_vec x diff
    sin = jnp.sqrt(cx * cx + cy * cy + cz * cz)  # (N, N, k)
    cos = rx * dx + ry * dy + rz * dz  # (N, N, k)
    cos = jnp.where(cos == 0, 0.0, cos)  # -0 (e.g. at p_j = p_i) as a sum's +0: arctan2(0, -0) would be 180 deg
    a_idx = jnp.arctan2(sin, cos) * (180.0 / math.pi / cfg.sigma_a)  # (N, N, k)
    if kk < k:  # clouds with fewer than k+1 points: pad with invalid neighbours
        a_idx = jnp.pad(a_idx, ((0, 0), (0, 0), (0, k - kk)))
        a_valid = jnp.pad(a_valid, ((0, 0), (0, k - kk)))
    return d_idx, a_idx, a_valid


def init_embedding(key, cfg: ModelConfig) -> dict:
    kd, ka = jax.random.split(key)
    h = cfg.hidden_dim
    # No biases: r_ij only enters the softmax scores as q_i . r_ij, where a bias of W^D or W^A (added before
    # the max over x, so it passes through) is constant over j and cancels (zero gradient).
    return {"proj_d": kp.init_linear(kd, h, h, bias=False), "proj_a": kp.init_linear(ka, h, h, bias=False)}


def _cheb_nodes(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points of the first kind x_j (m,) in (-1, 1) and the (m, m) map values -> coefficients."""
    j = np.arange(m)
    x = np.cos(np.pi * (j + 0.5) / m)
    d = 2.0 / m * np.cos(np.pi * j[:, None] * (j[None, :] + 0.5) / m)
    d[0] /= 2.0
    return x, d


def _cheb_values(x: jax.Array, m: int) -> jax.Array:
    """(...,) in [-1, 1] -> (..., m) Chebyshev polynomials T_0..T_{m-1} by the three-term recurrence."""
    def step(carry, _):
        prev, cur = carry
        return (cur, 2.0 * x * cur - prev), cur

    _, vals = jax.lax.scan(step, (jnp.ones_like(x), x), None, length=m - 1)  # (m - 1, ...) T_1..T_{m-1}
    return jnp.concatenate([jnp.ones_like(x)[..., None], jnp.moveaxis(vals, 0, -1)], axis=-1)


def _cheb_projection(p_lin: dict, t_max: jax.Array, m: int, dim: int) -> jax.Array:
    """Chebyshev coefficients (m, dim) of t -> linear(p_lin, sinusoid(t)) on [0, t_max] (differentiable in p)."""
    x, d = _cheb_nodes(m)
    t_nodes = (jnp.asarray(x, jnp.float32) + 1.0) * 0.5 * t_max  # (m,)
    f = kp.linear(p_lin, sinusoid(t_nodes, dim))  # (m, dim) projected sinusoid at the nodes
    return jnp.asarray(d, jnp.float32) @ f  # (m, dim)


def _masked_max(ra: jax.Array, a_valid: jax.Array):
    """ra (R, C, k, dim), a_valid (R, k) -> (ra with invalid x at the float minimum, its max over x (R, C, dim),
    whether the anchor has a valid x (R, 1, 1))."""
    ra = jnp.where(a_valid[:, None, :, None], ra, jnp.finfo(ra.dtype).min)
    return ra, jnp.max(ra, axis=2), jnp.any(a_valid, axis=1)[:, None, None]


def _max_over_neighbours(ra: jax.Array, a_valid: jax.Array) -> jax.Array:
    """ra (R, C, k, dim), a_valid (R, k) -> (R, C, dim): max over valid x (0 if the anchor has none)."""
    _, mx, has = _masked_max(ra, a_valid)
    return jnp.where(has, mx, 0.0)


def _cheb_tile(coef_d, coef_a, xd, xa, av):
    """One tile of Eq. (1) from Chebyshev coefficients: xd (R, C), xa (R, C, k), av (R, k) -> (R, C, dim)."""
    rd = _cheb_values(xd, coef_d.shape[0]) @ coef_d  # (R, C, dim)
    return rd + _angle_half(coef_a, xa, av)[0]


def _tile_coords(t, nt, tile):
    return (t // nt) * tile, (t % nt) * tile


@functools.partial(jax.custom_vjp, nondiff_argnums=(6,))
def _cheb_tiled(coef_d, coef_a, xd, xa, av, length, tile):
    """r (N, N, dim) over the tiles that hold real pairs only (a loop with a traced trip count).

    xd (N, N), xa (N, N, k) in [-1, 1]; av (N, k); length () real rows; N a multiple of ``tile``.
    Tiles made only of padded pairs are left at 0. A custom VJP because reverse mode cannot run through
    a loop of traced length; the backward loops over the same tiles (gradients w.r.t. the coefficients).
    """
    n, dim = xd.shape[0], coef_d.shape[1]
    nt = (length + tile - 1) // tile

    def body(t, out):
        i, j = _tile_coords(t, nt, tile)
        r = _cheb_tile(coef_d, coef_a, jax.lax.dynamic_slice(xd, (i, j), (tile, tile)),
                       jax.lax.dynamic_slice(xa, (i, j, 0), (tile, tile, xa.shape[2])),
                       jax.lax.dynamic_slice(av, (i, 0), (tile, av.shape[1])))
        return jax.lax.dynamic_update_slice(out, r, (i, j, 0))

    return jax.lax.fori_loop(0, nt * nt, body, jnp.zeros((n, n, dim), coef_d.dtype))


def _cheb_tiled_fwd(coef_d, coef_a, xd, xa, av, length, tile):
    return _cheb_tiled(coef_d, coef_a, xd, xa, av, length, tile), (coef_d, coef_a, xd, xa, av, length)


def _cheb_tiled_bwd(tile, res, g):
    coef_d, coef_a, xd, xa, av, length = res
    nt = (length + tile - 1) // tile

    def body(t, acc):
        i, j = _tile_coords(t, nt, tile)
        xd_t, xa_t, av_t = _tile_slices(xd, xa, av, i, j, tile)
        g_t = jax.lax.dynamic_slice(g, (i, j, 0), (tile, tile, g.shape[2]))  # (R, C, dim) cotangent of r
        dcd = jnp.einsum("rcm,rce->me", _cheb_values(xd_t, coef_d.shape[0]), g_t)
        return acc[0] + dcd, acc[1] + _angle_half_vjp(*_angle_half(coef_a, xa_t, av_t), g_t)

    dcd, dca = jax.lax.fori_loop(0, nt * nt, body, (jnp.zeros_like(coef_d), jnp.zeros_like(coef_a)))
    return dcd, dca, None, None, None, None


def _angle_half(coef_a, xa, av):
    """One tile's angle half r_a = max over valid neighbours x of T(xa_x) coef_a, with what its VJP needs:
    (r_a (R, C, dim), (va (R, C, k, Ma), ra (R, C, k, dim) masked, mx (R, C, dim), has (R, 1, 1)))."""
    va = _cheb_values(xa, coef_a.shape[0])  # (R, C, k, Ma)
    ra, mx, has = _masked_max(va @ coef_a, av)  # (R, C, k, dim), (R, C, dim), (R, 1, 1)
    return jnp.where(has, mx, 0.0), (va, ra, mx, has)


def _angle_half_vjp(r_a, saved, gr):
    """d coef_a of one tile's angle half (:func:`_angle_half`) for the cotangent gr (R, C, dim) of r_a. The max
    routes its cotangent to the arg-max neighbour, split evenly among ties (the rule ``jnp.max`` differentiates
    with)."""
    va, ra, mx, has = saved
    sel = (ra == mx[:, :, None, :]).astype(ra.dtype)  # (R, C, k, dim)
    w = sel / jnp.maximum(jnp.sum(sel, axis=2, keepdims=True), 1.0)
    return jnp.einsum("rcxm,rcxd->md", va, jnp.where(has[..., None], w * gr[:, :, None, :], 0.0))


_cheb_tiled.defvjp(_cheb_tiled_fwd, _cheb_tiled_bwd)


def _score_tile(q_t, coef_d, coef_a, xd, xa, av):
    """q_t (H, R, dim) . r over one tile -> (H, R, C).

    r = r_d + r_a (Eq. 1) is linear in the distance polynomials, so the distance half is q_t . (T(xd) coef_d)
    = (q_t coef_d^T) . T(xd): the queries are projected onto the Md coefficients once per row, and each pair
    costs Md MACs per head instead of Md x dim for r_d (the angle half, a max over neighbours, is not linear)."""
    u = jnp.einsum("hne,me->hnm", q_t, coef_d)  # (H, R, Md)
    s_d = jnp.einsum("hnm,ncm->hnc", u, _cheb_values(xd, coef_d.shape[0]))  # (H, R, C)
    return s_d + jnp.einsum("hne,nce->hnc", q_t, _angle_half(coef_a, xa, av)[0])


def _tile_slices(xd, xa, av, i, j, tile):
    return (jax.lax.dynamic_slice(xd, (i, j), (tile, tile)),
            jax.lax.dynamic_slice(xa, (i, j, 0), (tile, tile, xa.shape[2])),
            jax.lax.dynamic_slice(av, (i, 0), (tile, av.shape[1])))


@functools.partial(jax.custom_vjp, nondiff_argnums=(7,))
def _cheb_scores(qg, coef_d, coef_a, xd, xa, av, length, tile):
    """Geometric score term s[h, i, j] = qg[h, i] . r_ij (H, N, N) without ever storing r (N, N, dim).

    Tile by tile over the tiles holding real pairs (others stay 0): r_ij is rebuilt from the Chebyshev
    coefficients inside each tile, in the forward and again in the backward pass, so memory is O(H N^2)
    instead of O(N^2 dim) for r and each of its cotangents.
    """
    heads, n, dim = qg.shape
    nt = (length + tile - 1) // tile

    def body(t, out):
        i, j = _tile_coords(t, nt, tile)
        q_t = jax.lax.dynamic_slice(qg, (0, i, 0), (heads, tile, dim))
        s = _score_tile(q_t, coef_d, coef_a, *_tile_slices(xd, xa, av, i, j, tile))
        return jax.lax.dynamic_update_slice(out, s, (0, i, j))

    return jax.lax.fori_loop(0, nt * nt, body, jnp.zeros((heads, n, n), qg.dtype))


def _cheb_scores_fwd(qg, coef_d, coef_a, xd, xa, av, length, tile):
    return _cheb_scores(qg, coef_d, coef_a, xd, xa, av, length, tile), (qg, coef_d, coef_a, xd, xa, av, length)


def _score_tile_bwd(q_t, coef_d, coef_a, xd, xa, av, g_t):
    """Closed-form VJP of ``_score_tile`` w.r.t. (q_t, coef_d, coef_a) for one tile (g_t (H, R, C)).

    Written out rather than ``jax.vjp``: autodiff of the tile (polynomial values, matmuls, masked max over
    the k neighbours) ran ~10x slower than the forward tile on XLA CPU.
    """
    vd = _cheb_values(xd, coef_d.shape[0])  # (R, C, Md)
    r_a, saved = _angle_half(coef_a, xa, av)  # (R, C, dim)
    gu = jnp.einsum("hnc,ncm->hnm", g_t, vd)  # (H, R, Md) cotangent of u = q_t coef_d^T (see _score_tile)
    dq = jnp.einsum("hnc,nce->hne", g_t, r_a) + gu @ coef_d  # (H, R, dim)
    dcd = jnp.einsum("hnm,hne->me", gu, q_t)
    gr = jnp.einsum("hnm,hne->nme", g_t, q_t)  # (R, C, dim) cotangent of the angle half r_a
    return dq, dcd, _angle_half_vjp(r_a, saved, gr)


def _cheb_scores_bwd(tile, res, g):
    qg, coef_d, coef_a, xd, xa, av, length = res
    heads, _, dim = qg.shape
    nt = (length + tile - 1) // tile

    def body(t, acc):
        dq, dcd, dca = acc
        i, j = _tile_coords(t, nt, tile)
        q_t = jax.lax.dynamic_slice(qg, (0, i, 0), (heads, tile, dim))
        g_t = jax.lax.dynamic_slice(g, (0, i, j), (heads, tile, tile))
        dq_t, dcd_t, dca_t = _score_tile_bwd(q_t, coef_d, coef_a, *_tile_slices(xd, xa, av, i, j, tile), g_t)
        dq = jax.lax.dynamic_update_slice(dq, jax.lax.dynamic_slice(dq, (0, i, 0), (heads, tile, dim)) + dq_t,
                                          (0, i, 0))
        return dq, dcd + dcd_t, dca + dca_t

    init = (jnp.zeros_like(qg), jnp.zeros_like(coef_d), jnp.zeros_like(coef_a))
    dq, dcd, dca = jax.lax.fori_loop(0, nt * nt, body, init)
    return dq, dcd, dca, None, None, None, None


_cheb_scores.defvjp(_cheb_scores_fwd, _cheb_scores_bwd)


def geometric_scores(p: dict, points: jax.Array, length: jax.Array, cfg: ModelConfig):
    """A function qg (H, N, dim) -> (H, N, N), s[h, i, j] = qg[h, i] . r_ij with r of Eq. (1) for this cloud.

    Chebyshev method: r built once tile by tile and contracted by each layer when it fits
    ``cfg.embed_share_mib`` (:func:`shares_embedding`), else fused and tiled inside the scores (r never
    stored; see ``_cheb_scores``). Exact method: r materialised once and contracted. Padded i or j entries are
    junk or 0; mask them.
    """
    if cfg.embed_method == "exact" or shares_embedding(points.shape[0], cfg):
        r = geometric_embedding(p, points, length, cfg)  # (N, N, dim)
        return lambda qg: jnp.einsum("hne,nme->hnm", qg, r)
    g = _prepare(p, points, length, cfg)
    n, chunk = g["n"], g["chunk"]
    n_pad = g["xd"].shape[0]

    def scores(qg):
        qp = qg if n_pad == n else jnp.pad(qg, ((0, 0), (0, n_pad - n), (0, 0)))
        s = _cheb_scores(qp, g["coef_d"], g["coef_a"], g["xd"], g["xa"], g["a_valid"], length, chunk)
        return s[:, :n, :n]

    return scores


def shares_embedding(n: int, cfg: ModelConfig) -> bool:
    """Whether the chebyshev r (n, n, hidden_dim) of a cloud of n rows (padded) is stored once and shared by the
    self-attention layers (``cfg.embed_share_mib``) rather than rebuilt inside each layer's fused scores."""
    chunk = cfg.embed_chunk if 0 < cfg.embed_chunk < n else n
    n_pad = -(-n // chunk) * chunk
    return cfg.embed_method == "chebyshev" and n_pad * n_pad * cfg.hidden_dim * 4 <= cfg.embed_share_mib * 2**20


def _prepare(p: dict, points: jax.Array, length: jax.Array, cfg: ModelConfig):
    """Indices padded to a multiple of the tile, and (chebyshev) the coefficients and clipped abscissae."""
    if cfg.embed_method not in ("chebyshev", "exact"):
        raise ValueError(f"embed_method must be 'chebyshev' or 'exact', got {cfg.embed_method!r}")
    d_idx, a_idx, a_valid = geometry_indices(points, length, cfg)
    n = points.shape[0]
    dim = cfg.hidden_dim
    valid = jnp.arange(n) < length
    d_max = jnp.max(jnp.where(valid[:, None] & valid[None, :], d_idx, 0.0))
    d_max = jnp.where(d_max > 0, d_max, 1.0)
    chunk = cfg.embed_chunk if 0 < cfg.embed_chunk < n else n
    n_pad = -(-n // chunk) * chunk
    if n_pad != n:
        d_idx = jnp.pad(d_idx, ((0, n_pad - n), (0, n_pad - n)))
        a_idx = jnp.pad(a_idx, ((0, n_pad - n), (0, n_pad - n), (0, 0)))
        a_valid = jnp.pad(a_valid, ((0, n_pad - n), (0, 0)))
    if cfg.embed_method == "exact":
        return {"d_idx": d_idx, "a_idx": a_idx, "a_valid": a_valid, "chunk": chunk, "n": n}
    a_max = 180.0 / cfg.sigma_a
    return {
        "coef_d": _cheb_projection(p["proj_d"], d_max, cfg.embed_nodes_d, dim),  # (Md, dim)
        "coef_a": _cheb_projection(p["proj_a"], a_max, cfg.embed_nodes_a, dim),  # (Ma, dim)
        "xd": jnp.clip(2.0 * d_idx / d_max - 1.0, -1.0, 1.0),  # clip: padded pairs may fall outside
        "xa": jnp.clip(2.0 * a_idx / a_max - 1.0, -1.0, 1.0),
        "a_valid": a_valid, "length": length, "chunk": chunk, "n": n,
    }


def geometric_embedding(p: dict, points: jax.Array, length: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Eq. (1) for one cloud: points (N, 3) -> r (N, N, hidden_dim) (entries with a padded i or j are junk
    or 0; mask them).

    ``cfg.embed_method == "chebyshev"`` (default) evaluates each projected sinusoid t -> sin(t) W + b, a
    smooth function of one scalar, through its Chebyshev interpolant on [0, t_max] (t_max = the largest
    real distance index, or 180 / sigma_a for angles): ``embed_nodes_*`` polynomial values per pair instead
    of ``hidden_dim`` sin/cos values, so the cost per pair drops from hidden^2 to nodes * hidden MACs and no
    transcendental is evaluated per pair. The interpolant matches the sinusoid to ~1e-8 while
    t_max <= (nodes - 16) / 0.6. It runs over ``embed_chunk`` x ``embed_chunk`` tiles and skips tiles that
    hold only padded pairs. ``"exact"``: the sinusoid then the matmul, in row chunks under
    ``jax.checkpoint`` (the (N, N, k, hidden) tensors exist chunk by chunk only).
    """
    g = _prepare(p, points, length, cfg)
    n, chunk, dim = g["n"], g["chunk"], cfg.hidden_dim
    if cfg.embed_method == "chebyshev":
        r = _cheb_tiled(g["coef_d"], g["coef_a"], g["xd"], g["xa"], g["a_valid"], length, chunk)
        return r[:n, :n]
    d_idx, a_idx, a_valid = g["d_idx"], g["a_idx"], g["a_valid"]
    n_pad = d_idx.shape[0]
    nc = n_pad // chunk

    def rows(args):
        dr, ar, vr = args
        rd = kp.linear(p["proj_d"], sinusoid(dr, dim))  # (chunk, N, dim)
        ra = kp.linear(p["proj_a"], sinusoid(ar, dim))  # (chunk, N, k, dim)
        return rd + _max_over_neighbours(ra, vr)

    r = jax.lax.map(
        jax.checkpoint(rows),
        (d_idx[:, :n].reshape(nc, chunk, n), a_idx[:, :n].reshape(nc, chunk, n, -1), a_valid.reshape(nc, chunk, -1)),
    )  # (nc, chunk, N, dim)
    return r.reshape(n_pad, n, dim)[:n]


# --------------------------------------------------------------------------------------------- attention
def init_attention_layer(key, d: int, geometric: bool) -> dict:
    ks = jax.random.split(key, 7)
    p = {
        "q": kp.init_linear(ks[0], d, d),
        # no key bias: q_i . b is constant over the keys j and cancels in the softmax (zero gradient)
        "k": kp.init_linear(ks[1], d, d, bias=False),
        "v": kp.init_linear(ks[2], d, d),
        "out": kp.init_linear(ks[3], d, d),
        "norm1": kp.init_norm(d),
        "ff1": kp.init_linear(ks[4], d, 2 * d),
        "ff2": kp.init_linear(ks[5], 2 * d, d),
        "norm2": kp.init_norm(d),
    }
    if geometric:
        # W^g has no bias: a bias term adds q_i.b to every score of row i and cancels in the softmax.
        p["g"] = kp.init_linear(ks[6], d, d, bias=False)
    return p


def attention_layer(p: dict, x: jax.Array, mem: jax.Array, mem_mask: jax.Array, heads: int,
                    geo=None) -> jax.Array:
    """One (geometric self- or cross-) attention layer for one cloud.

    Args:
      x: (N, D) queries; mem: (M, D) keys/values; mem_mask: (M,) bool real keys;
      geo: for geometric self-attention (then M = N) either the (N, N, D) embedding r_ij or a function
        qg (H, N, D) -> (H, N, N) giving qg[h, i] . r_ij (``geometric_scores``); None for cross-attention.
    Returns (N, D).
    """
    n, d = x.shape
    dh = d // heads
    q = kp.linear(p["q"], x).reshape(n, heads, dh)  # (N, H, dh)
    k = kp.linear(p["k"], mem).reshape(-1, heads, dh)  # (M, H, dh)
    v = kp.linear(p["v"], mem).reshape(-1, heads, dh)  # (M, H, dh)
    scores = jnp.einsum("nhc,mhc->hnm", q, k)  # (H, N, M)
    if geo is not None:
        wg = p["g"]["w"].reshape(d, heads, dh)  # (D_emb, H, dh)
        qg = jnp.einsum("nhc,ehc->hne", q, wg)  # (H, N, D_emb) = W^g_h q_ih
        if callable(geo):
            scores = scores + geo(qg)  # (H, N, M)
        else:
            scores = scores + jnp.einsum("hne,nme->hnm", qg, geo)  # (H, N, M)
    scores = scores / math.sqrt(dh)
    scores = jnp.where(mem_mask[None, None, :], scores, jnp.finfo(scores.dtype).min)
    attn = jax.nn.softmax(scores, axis=-1)  # (H, N, M)
    z = jnp.einsum("hnm,mhc->nhc", attn, v).reshape(n, d)  # (N, D)
    x = kp.layer_norm(p["norm1"], x + kp.linear(p["out"], z))
    ff = kp.linear(p["ff2"], jax.nn.relu(kp.linear(p["ff1"], x)))  # (N, D)
    return kp.layer_norm(p["norm2"], x + ff)


def init_transformer(key, cfg: ModelConfig) -> dict:
    ks = jax.random.split(key, len(cfg.blocks) + 3)
    d = cfg.hidden_dim
    if d % cfg.num_heads:
        raise ValueError(f"hidden_dim {d} not divisible by num_heads {cfg.num_heads}")
    for b in cfg.blocks:
        if b not in ("self", "cross"):
            raise ValueError(f"unknown block {b!r}; use 'self' or 'cross'")
    return {
        "embedding": init_embedding(ks[0], cfg),
        "in_proj": kp.init_linear(ks[1], cfg.transformer_input_dim, d),
        "blocks": [init_attention_layer(k, d, b == "self") for k, b in zip(ks[3:], cfg.blocks, strict=True)],
        "out_proj": kp.init_linear(ks[2], d, cfg.output_dim),
    }


def transformer(p: dict, points: jax.Array, feats: jax.Array, lengths: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Geometric transformer on both clouds' superpoints.

    Args: points (2, Nc, 3), feats (2, Nc, transformer_input_dim), lengths (2,) (cloud 0 = ref, 1 = src).
    Returns (2, Nc, output_dim) un-normalised features (padded rows 0).
    """
    n = points.shape[1]
    mask = jnp.arange(n)[None, :] < lengths[:, None]  # (2, Nc)
    # per cloud (not vmapped: the tiled embedding loops over a traced number of tiles per cloud)
    geo = [geometric_scores(p["embedding"], points[c], lengths[c], cfg) for c in range(2)]
    x = kp.linear(p["in_proj"], feats)  # (2, Nc, D)
    heads = cfg.num_heads
    for bp, kind in zip(p["blocks"], cfg.blocks, strict=True):
        if kind == "self":
            x = jnp.stack([attention_layer(bp, x[c], x[c], mask[c], heads, geo[c]) for c in range(2)])
        else:
            ref = attention_layer(bp, x[0], x[1], mask[1], heads)  # ref attends to src
            src = attention_layer(bp, x[1], ref, mask[0], heads)  # src attends to the updated ref
            x = jnp.stack([ref, src])
    x = kp.linear(p["out_proj"], x)  # (2, Nc, output_dim)
    return jnp.where(mask[..., None], x, 0.0)
