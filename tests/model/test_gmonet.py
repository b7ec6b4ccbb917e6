"""The whole network: outputs contract, padding/translation invariance, jit vs eager, gradients, no retrace,
parameter count of the 3DMatch preset."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.config import get_config
from gmonet_jax.model import attention, gmonet
from gmonet_jax.model import kpconv as kp
from tests.model.tiny_pyramid import cloud_levels, make_pyramid, random_pair

CFG = get_config("test").model
TRACES = {"n": 0}


def _counted_apply(params, batch, cfg):
    TRACES["n"] += 1  # runs once per trace, not per call
    return gmonet.apply(params, batch, cfg)


APPLY = jax.jit(_counted_apply, static_argnums=2)


@pytest.fixture(scope="module")
def pair():
    batch, clouds = random_pair(n=260, seed=0)
    params = gmonet.init(jax.random.key(0), batch, CFG)
    return batch, clouds, params, APPLY(params, batch, CFG)


def _real(out: gmonet.Outputs):
    """Per cloud, the real rows of every per-point output."""
    res = {}
    for name in ("fine_feats", "fine_overlap_logits", "coarse_feats", "coarse_overlap_logits"):
        mask = out.fine_mask if name.startswith("fine") else out.coarse_mask
        arr = np.asarray(getattr(out, name))
        res[name] = [arr[c][np.asarray(mask[c])] for c in range(2)]
    return res


def test_outputs_contract(pair):
    batch, _, _, out = pair
    assert set(out._fields) == {
        "fine_points", "fine_feats", "fine_overlap_logits", "fine_overlap", "fine_mask", "fine_norms",
        "coarse_points", "coarse_feats", "coarse_overlap_logits", "coarse_overlap", "coarse_mask"}
    nf, nc = batch.points[CFG.fine_level].shape[1], batch.points[-1].shape[1]
    assert out.fine_feats.shape == (2, nf, CFG.fine_dim)
    assert out.coarse_feats.shape == (2, nc, CFG.output_dim)
    assert out.fine_overlap.shape == out.fine_mask.shape == out.fine_norms.shape == (2, nf)
    real = np.asarray(out.fine_norms)[np.asarray(out.fine_mask)]
    assert np.all(np.isfinite(real)) and np.all(real > 0)  # the raw features' norms (normalised away in fine_feats)
    assert out.coarse_overlap.shape == out.coarse_mask.shape == (2, nc)
    assert out.fine_mask.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(out.fine_mask.sum(1)), batch.lengths[:, CFG.fine_level])
    np.testing.assert_array_equal(np.asarray(out.coarse_mask.sum(1)), batch.lengths[:, -1])
    for f, m in ((out.fine_feats, out.fine_mask), (out.coarse_feats, out.coarse_mask)):
        norms = np.linalg.norm(np.asarray(f), axis=-1)
        np.testing.assert_allclose(norms[np.asarray(m)], 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.fine_overlap), np.asarray(jax.nn.sigmoid(out.fine_overlap_logits)))
    for leaf in out:
        assert np.all(np.isfinite(np.asarray(leaf, dtype=np.float64)))


def test_padding_invariance(pair):
    batch, clouds, params, out = pair
    bigger = [p.shape[1] + extra for p, extra in zip(batch.points, (37, 19, 9), strict=True)]
    big = make_pyramid(clouds, 0.05, 0.125, 16, budgets=bigger)
    out_big = APPLY(params, big, CFG)
    a, b = _real(out), _real(out_big)
    for name in a:
        for c in range(2):
            np.testing.assert_allclose(b[name][c], a[name][c], rtol=1e-4, atol=2e-5, err_msg=name)
    assert np.all(np.asarray(out_big.fine_feats)[~np.asarray(out_big.fine_mask)] == 0)


def test_translation_invariance(pair):
    """KPConv sees relative offsets and the embedding distances/angles: shifting either cloud changes nothing."""
    batch, clouds, params, out = pair
    shift = [np.array([1.5, -2.0, 0.7]), np.array([-3.0, 0.25, 4.0])]
    moved = [[lv + shift[c] for lv in clouds[c]] for c in range(2)]
    out_m = APPLY(params, make_pyramid(moved, 0.05, 0.125, 16), CFG)
    a, b = _real(out), _real(out_m)
    for name in a:
        for c in range(2):
            np.testing.assert_allclose(b[name][c], a[name][c], rtol=1e-3, atol=1e-4, err_msg=name)


@pytest.mark.slow
def test_jit_matches_eager(pair):
    """Op-by-op dispatch (no outer jit) agrees with the jitted network."""
    batch, _, params, out = pair
    eager = gmonet.apply(params, batch, CFG)
    for name, x, y in zip(out._fields, out, eager, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5, err_msg=name)


def _toy_loss(out: gmonet.Outputs, batch) -> jax.Array:
    """A loss touching every output head: feature agreement, overlap BCE-like terms."""
    fm, cm = out.fine_mask, out.coarse_mask
    f = jnp.sum(out.fine_feats[0, :5] * out.fine_feats[1, :5])
    c = jnp.sum(out.coarse_feats[0, :5] @ out.coarse_feats[1, :5].T)
    fo = jnp.sum(jnp.where(fm, jax.nn.softplus(out.fine_overlap_logits) * (1 + jnp.arange(fm.shape[1])), 0.0))
    co = jnp.sum(jnp.where(cm, jax.nn.softplus(-out.coarse_overlap_logits) * (1 + jnp.arange(cm.shape[1])), 0.0))
    return f + c + 1e-3 * fo + 1e-2 * co


@pytest.mark.slow
def test_gradients_reach_every_parameter(real_3dmatch):
    """On a crop of the real pair: every parameter leaf gets a finite, non-zero gradient."""
    d = np.load(real_3dmatch / "7-scenes-redkitchen__0__1.npz")
    crops = []
    for key in ("ref", "src"):
        p = d[key].astype(np.float64)
        lo = np.median(p, axis=0) - 0.35
        crops.append(p[np.all((p >= lo) & (p <= lo + 0.7), axis=1)])
    clouds = [cloud_levels(p, 0.05, 3) for p in crops]
    batch = make_pyramid(clouds, 0.05, 0.125, 16)
    params = gmonet.init(jax.random.key(1), batch, CFG)
    grads = jax.jit(jax.grad(lambda p: _toy_loss(gmonet.apply(p, batch, CFG), batch)))(params)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    assert len(flat) == len(jax.tree_util.tree_leaves(params))
    top = max(float(np.abs(np.asarray(g)).max()) for _, g in flat)
    for path, g in flat:
        g = np.asarray(g)
        name = jax.tree_util.keystr(path)
        assert np.all(np.isfinite(g)), name
        # relative threshold: a mathematically zero gradient shows up as float round-off (~1e-8 of the top)
        assert np.abs(g).max() > 1e-6 * top, f"(numerically) zero gradient for {name}"


def test_no_retrace_for_same_budget(pair):
    """A different pair padded to the same budget reuses the compiled network (trace counter unchanged)."""
    batch, _, params, out = pair
    budgets = [p.shape[1] for p in batch.points]
    other, _ = random_pair(n=200, seed=7, budgets=budgets)
    assert not np.array_equal(other.lengths, batch.lengths)
    before = TRACES["n"]
    o2 = APPLY(params, other, CFG)
    assert TRACES["n"] == before >= 1
    assert not np.allclose(np.asarray(o2.coarse_feats[0, :5]), np.asarray(out.coarse_feats[0, :5]))


REFERENCE_PARAMS = 9_829_377  # GeoTransformer 3DMatch model (reference-notes section 1)


def test_3dmatch_param_count_accounted():
    cfg = get_config("3dmatch").model
    ours = gmonet.param_count(cfg)
    # Differences to the reference, item by item:
    dec_ref = 1536 * 512 + 512 + 2 * 512  # reference decoder3: [backbone 1024 | skip 512] -> 512 + GN
    dec_ours = (256 + 1 + 512) * 512 + 512 + 2 * 512  # ours: [transformer 256 | overlap 1 | skip 512] -> 512
    last_ref = 768 * 256 + 256  # reference decoder2 -> 256 (its last layer: the fine level is level 1)
    # ours goes on to the input points (paper Fig. 1, three upsampling layers): [512 | skip 256] -> 256 with GN,
    # then [256 | skip 128] -> 32 features + 1 fine overlap logit
    last_ours = (768 * 256 + 256 + 2 * 256) + (384 * 33 + 33)
    coarse_head = 256 + 1  # GMONet's coarse overlap projection
    w_g_bias = 3 * 256  # the 3 self-attention W^g biases (cancel in the softmax) are omitted
    key_bias = 6 * 256  # so are the 6 key-projection biases (q_i . b_k is constant over keys j)
    emb_bias = 2 * 256  # and the W^D, W^A biases of the embedding (r_ij only enters as q_i . r_ij)
    # KPConv / unary biases right before a one-channel-per-group GroupNorm (32 channels, 32 groups) cancel
    # exactly and are omitted: KPConv and unary1 of the two 32-channel bottlenecks.
    gn_cancelled = 2 * 32 + 2 * 32
    ot_alpha = 1  # GeoTransformer's learnable optimal-transport dustbin score (no counterpart here)
    expected = (REFERENCE_PARAMS - dec_ref + dec_ours - last_ref + last_ours + coarse_head
                - w_g_bias - key_bias - emb_bias - gn_cancelled - ot_alpha)
    assert ours == expected
    assert abs(ours - REFERENCE_PARAMS) / REFERENCE_PARAMS < 0.05


def _plain_influence(kpoints, sigma, q_points, s_points, neighbors, s_length):
    """KPConv's influences as first written: distances by a reduction over the coordinate axis."""
    valid = neighbors < s_length
    diff = (kp.gather_rows(s_points, neighbors) - q_points[:, None, :])[:, :, None, :] - kpoints
    return jnp.maximum(1.0 - jnp.sqrt(jnp.sum(jnp.square(diff), axis=-1)) / sigma, 0.0) * valid[..., None]


def _plain_geometry(points, length, cfg):
    """attention.geometry_indices (masked conventions) as first written: jnp.cross and norms over the last axis."""
    n = points.shape[0]
    valid = jnp.arange(n) < length
    diff = points[None, :, :] - points[:, None, :]
    sq = jnp.sum(jnp.square(diff), axis=-1)
    top, knn = jax.lax.top_k(jnp.where(valid[None, :] & ~jnp.eye(n, dtype=bool), -sq, -jnp.inf), cfg.angle_k)
    ref_vec = jnp.take(points, knn, axis=0) - points[:, None, :]
    sin = jnp.linalg.norm(jnp.cross(ref_vec[:, None, :, :], diff[:, :, None, :]), axis=-1)
    cos = jnp.sum(ref_vec[:, None, :, :] * diff[:, :, None, :], axis=-1)
    return (jnp.sqrt(sq) / cfg.sigma_d, jnp.arctan2(sin, cos) * (180.0 / np.pi / cfg.sigma_a), jnp.isfinite(top))


def test_geometry_formulations_match_the_plain_ones(pair, monkeypatch):
    """The network's outputs and gradients with its fast geometry (KPConv influences shared by the layers of a
    level and written coordinate by coordinate; the embedding's distances and angles likewise) equal those with
    the plain formulas, each layer computing its own influences."""
    batch, _, params, out = pair
    loss = lambda p: _toy_loss(gmonet.apply(p, batch, CFG), batch)
    grads = jax.jit(jax.grad(loss))(params)
    monkeypatch.setattr(kp, "influences", lambda kernel, hood: jax.vmap(
        _plain_influence, in_axes=(None, None, 0, 0, 0, 0))(kernel.points, kernel.sigma, hood.q_points,
                                                            hood.s_points, hood.neighbors, hood.s_lengths))
    monkeypatch.setattr(attention, "geometry_indices", _plain_geometry)
    plain = gmonet.apply(params, batch, CFG)
    for name, x, y in zip(out._fields, out, plain, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6, err_msg=name)
    plain_grads = jax.jit(jax.grad(loss))(params)
    top = max(float(np.abs(np.asarray(g)).max()) for g in jax.tree.leaves(grads))
    for (path, g), want in zip(jax.tree_util.tree_flatten_with_path(grads)[0], jax.tree.leaves(plain_grads),
                               strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-4, atol=1e-6 * top,
                                   err_msg=jax.tree_util.keystr(path))
