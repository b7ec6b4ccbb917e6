"""Geometric structure embedding and attention: naive references, rigid invariance, masking, chunking."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.config import get_config
from gmonet_jax.geometry import euler_zyx_to_rotation
from gmonet_jax.model import attention as att

CFG = get_config("test").model
EMBED = jax.jit(att.geometric_embedding, static_argnums=3)


def _naive_embedding(p, pts, cfg):
    """Eq. (1) by loops over anchors: pts (n, 3) real points only -> (n, n, h)."""
    n, h = len(pts), cfg.hidden_dim
    w_d, b_d = np.asarray(p["proj_d"]["w"]), np.asarray(p["proj_d"].get("b", 0.0))
    w_a, b_a = np.asarray(p["proj_a"]["w"]), np.asarray(p["proj_a"].get("b", 0.0))
    freqs = np.exp(np.arange(0, h, 2) * (-math.log(10000.0) / h))

    def sin_emb(x):
        e = np.zeros(h)
        e[0::2], e[1::2] = np.sin(x * freqs), np.cos(x * freqs)
        return e

    out = np.zeros((n, n, h))
    for i in range(n):
        d = np.linalg.norm(pts - pts[i], axis=1)
        d[i] = np.inf
        knn = np.argsort(d)[: cfg.angle_k]
        for j in range(n):
            rd = sin_emb(np.linalg.norm(pts[j] - pts[i]) / cfg.sigma_d) @ w_d + b_d
            ras = []
            for x in knn:
                u, v = pts[x] - pts[i], pts[j] - pts[i]
                ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), u @ v))
                ras.append(sin_emb(ang / cfg.sigma_a) @ w_a + b_a)
            out[i, j] = rd + np.max(ras, axis=0)
    return out


def _padded(pts, budget, fill=0.0):
    out = np.full((budget, 3), fill, np.float32)
    out[: len(pts)] = pts
    return out


@pytest.mark.parametrize("method", ["exact", "chebyshev"])
def test_embedding_matches_naive_and_ignores_padding(method):
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 3, (9, 3)).astype(np.float32)  # distance indices up to ~25
    p = att.init_embedding(jax.random.key(0), CFG)
    want = _naive_embedding(p, pts.astype(np.float64), CFG)
    cfg = CFG.replace(embed_method=method)
    got = np.asarray(EMBED(p, pts, jnp.int32(9), cfg.replace(embed_chunk=0)))
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
    # padded budget, chunked rows (13 is not a multiple of 4), padding rows next to a real point: they must
    # not enter any kNN nor change real entries
    padded = _padded(pts, 13)
    padded[9:] = pts[0] + 1e-3
    got = np.asarray(EMBED(p, padded, jnp.int32(9), cfg.replace(embed_chunk=4)))
    np.testing.assert_allclose(got[:9, :9], want, rtol=2e-4, atol=2e-4)
    assert np.abs(want).max() > 0.5


def _random_rigid(seed):
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = euler_zyx_to_rotation(rng.uniform(0, 2 * np.pi, 3))
    t[:3, 3] = rng.uniform(-3, 3, 3)
    return t


def test_embedding_rigid_invariance():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 2, (20, 3)).astype(np.float32)
    t = _random_rigid(2)
    moved = (pts @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
    p = att.init_embedding(jax.random.key(1), CFG)
    a = EMBED(p, pts, jnp.int32(20), CFG)
    b = EMBED(p, moved, jnp.int32(20), CFG)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=2e-3)


def test_self_attention_matches_explicit_formula():
    """The per-head (W^g q).r_ij evaluation equals Eq. (2) with the explicit (N, N, D) r W^g tensor."""
    rng = np.random.default_rng(3)
    n, d, heads = 7, CFG.hidden_dim, CFG.num_heads
    p = att.init_attention_layer(jax.random.key(3), d, geometric=True)
    x = rng.normal(size=(n, d)).astype(np.float32)
    emb = rng.normal(size=(n, n, d)).astype(np.float32)
    mask = np.arange(n) < 5
    got = np.asarray(att.attention_layer(p, x, x, mask, heads, emb))

    def lin(q, z):
        return z @ np.asarray(q["w"]) + (np.asarray(q["b"]) if "b" in q else 0)

    def ln(q, z):
        mu, var = z.mean(-1, keepdims=True), z.var(-1, keepdims=True)
        return (z - mu) / np.sqrt(var + 1e-5) * np.asarray(q["scale"]) + np.asarray(q["bias"])

    dh = d // heads
    q, k, v = lin(p["q"], x), lin(p["k"], x), lin(p["v"], x)
    g = lin(p["g"], emb)  # (n, n, d)
    z = np.zeros((n, d))
    for h in range(heads):
        sl = slice(h * dh, (h + 1) * dh)
        s = np.einsum("nc,nmc->nm", q[:, sl], k[None, :, sl] + g[:, :, sl]) / np.sqrt(dh)
        s[:, ~mask] = -np.inf
        a = np.exp(s - s.max(1, keepdims=True))
        a /= a.sum(1, keepdims=True)
        z[:, sl] = a @ v[:, sl]
    y = ln(p["norm1"], x + lin(p["out"], z))
    want = ln(p["norm2"], y + lin(p["ff2"], np.maximum(lin(p["ff1"], y), 0)))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_transformer_rigid_invariance_and_padding():
    """Independent rigid motions of either cloud leave the stack's output unchanged; so does padding."""
    rng = np.random.default_rng(4)
    n = (14, 11)
    budget = 16
    pts = np.zeros((2, budget, 3), np.float32)
    feats = np.zeros((2, budget, CFG.transformer_input_dim), np.float32)
    for c in range(2):
        pts[c, : n[c]] = rng.uniform(0, 1.5, (n[c], 3))
        feats[c, : n[c]] = rng.normal(size=(n[c], CFG.transformer_input_dim))
    lengths = jnp.asarray(n, jnp.int32)
    p = att.init_transformer(jax.random.key(4), CFG)
    run = jax.jit(lambda pt, ft, ln: att.transformer(p, pt, ft, ln, CFG))
    base = np.asarray(run(pts, feats, lengths))
    moved = pts.copy()
    for c in range(2):
        t = _random_rigid(10 + c)
        moved[c, : n[c]] = pts[c, : n[c]] @ t[:3, :3].T + t[:3, 3]
    out = np.asarray(run(moved, feats, lengths))
    for c in range(2):
        np.testing.assert_allclose(out[c, : n[c]], base[c, : n[c]], rtol=1e-3, atol=1e-3)
    # bigger budget with garbage padding rows: real outputs unchanged, padded outputs zero
    big_p = np.concatenate([pts, rng.normal(size=(2, 8, 3)).astype(np.float32)], axis=1)
    big_f = np.concatenate([feats, rng.normal(size=(2, 8, feats.shape[2])).astype(np.float32)], axis=1)
    big_p[:, n[0]:budget] = rng.normal(size=(2, budget - n[0], 3))
    out2 = np.asarray(jax.jit(lambda pt, ft, ln: att.transformer(p, pt, ft, ln, CFG))(big_p, big_f, lengths))
    for c in range(2):
        np.testing.assert_allclose(out2[c, : n[c]], base[c, : n[c]], rtol=1e-4, atol=1e-4)
        assert np.all(out2[c, n[c]:] == 0)
    # the cross blocks do couple the clouds: changing the source changes the reference output
    feats3 = feats.copy()
    feats3[1, : n[1]] += 1.0
    out3 = np.asarray(run(pts, feats3, lengths))
    assert np.abs(out3[0, : n[0]] - base[0, : n[0]]).max() > 1e-3


def test_chebyshev_tiled_embedding_gradients_match_exact():
    """The tiled custom-VJP path gives the same parameter gradients as autodiff through the exact path."""
    rng = np.random.default_rng(5)
    n, budget = 11, 16
    pts = _padded(rng.uniform(0, 2, (n, 3)).astype(np.float32), budget)
    w = jnp.asarray(rng.normal(size=(n, n, CFG.hidden_dim)), jnp.float32)
    p = att.init_embedding(jax.random.key(5), CFG)

    def loss(q, method):
        r = att.geometric_embedding(q, pts, jnp.int32(n), CFG.replace(embed_method=method, embed_chunk=4))
        return jnp.sum(r[:n, :n] * w)

    ge = jax.jit(jax.grad(loss), static_argnums=1)
    g_exact, g_cheb = ge(p, "exact"), ge(p, "chebyshev")
    for a, b in zip(jax.tree_util.tree_leaves(g_exact), jax.tree_util.tree_leaves(g_cheb), strict=True):
        scale = np.abs(np.asarray(a)).max()
        assert scale > 0
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-4 * scale, rtol=1e-3)


@pytest.mark.parametrize("share_mib", [0.0, 64.0])
def test_fused_scores_match_exact_with_gradients(share_mib):
    """geometric_scores: the Chebyshev paths (custom VJPs) - fused in tiles inside the scores (share_mib 0) or
    r built once in tiles and contracted (shared) - vs the materialised exact r, values and gradients w.r.t.
    the embedding parameters and the projected queries."""
    rng = np.random.default_rng(7)
    n, budget, heads = 11, 16, CFG.num_heads
    pts = _padded(rng.uniform(0, 2, (n, 3)).astype(np.float32), budget)
    qg = jnp.asarray(rng.normal(size=(heads, budget, CFG.hidden_dim)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(heads, n, n)), jnp.float32)
    p = att.init_embedding(jax.random.key(7), CFG)

    def loss(q, x, method):
        cfg = CFG.replace(embed_method=method, embed_chunk=8, embed_share_mib=share_mib)
        assert att.shares_embedding(budget, cfg) == (method == "chebyshev" and share_mib > 0)
        s = att.geometric_scores(q, pts, jnp.int32(n), cfg)(x)
        return jnp.sum(s[:, :n, :n] * w)

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), static_argnums=2)
    (l_e, g_e), (l_c, g_c) = vg(p, qg, "exact"), vg(p, qg, "chebyshev")
    np.testing.assert_allclose(float(l_c), float(l_e), rtol=1e-4)
    for a, b in zip(jax.tree_util.tree_leaves(g_e), jax.tree_util.tree_leaves(g_c), strict=True):
        scale = np.abs(np.asarray(a)).max()
        assert scale > 0
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-3 * scale, rtol=1e-3)
    # rows of padded queries carry no gradient
    assert np.all(np.asarray(g_c[1])[:, n:] == 0)


@pytest.mark.slow
@pytest.mark.parametrize("share_mib", [0.0, 64.0])
def test_fused_chebyshev_transformer_matches_exact_with_gradients(share_mib):
    """The fused tiled score path (r never stored, custom VJP) equals the exact, materialised one: outputs and
    gradients w.r.t. every transformer parameter, on clouds with padding."""
    rng = np.random.default_rng(6)
    n, budget = (13, 9), 16
    pts = np.zeros((2, budget, 3), np.float32)
    feats = np.zeros((2, budget, CFG.transformer_input_dim), np.float32)
    for c in range(2):
        pts[c, : n[c]] = rng.uniform(0, 2, (n[c], 3))
        feats[c, : n[c]] = rng.normal(size=(n[c], CFG.transformer_input_dim))
    lengths = jnp.asarray(n, jnp.int32)
    w = jnp.asarray(rng.normal(size=(2, budget, CFG.output_dim)), jnp.float32)
    p = att.init_transformer(jax.random.key(6), CFG)

    def loss(q, method):
        cfg = CFG.replace(embed_method=method, embed_chunk=8, embed_share_mib=share_mib)
        return jnp.sum(att.transformer(q, pts, feats, lengths, cfg) * w)

    vg = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    (l_exact, g_exact), (l_cheb, g_cheb) = vg(p, "exact"), vg(p, "chebyshev")
    np.testing.assert_allclose(float(l_cheb), float(l_exact), rtol=1e-4)
    flat_e = jax.tree_util.tree_flatten_with_path(g_exact)[0]
    for (path, a), b in zip(flat_e, jax.tree_util.tree_leaves(g_cheb), strict=True):
        scale = np.abs(np.asarray(a)).max()
        assert scale > 0, jax.tree_util.keystr(path)
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-3 * scale, rtol=1e-3,
                                   err_msg=jax.tree_util.keystr(path))
