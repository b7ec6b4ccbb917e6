"""The "patches" grouping (lgr.patches): superpoint matches -> per-patch mutual matches by entropic OT -> LGR."""

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.registration.lgr.patches import VERIFICATION, coarse_matches, register_patches
from tests.registration.conftest import lgr_config, perfect_outputs


def test_gmonet_outputs_to_lgr_recover_the_pair():
    """Coarse matches -> per-patch mutual matches by entropic OT -> LGR, on perfect features: the GT transform."""
    out, batch, t, cfg = perfect_outputs(0)
    config = lgr_config(grouping="patches", num_coarse=32, acceptance_radius=0.1, refinements=5)
    res, corr = register_patches(out, jnp.asarray(batch.patches), jnp.asarray(batch.lengths), cfg.data.fine_level,
                                 config)
    assert bool(res.ok) and int(res.num_inliers) > 50
    est = np.asarray(res.transform)
    rot_err = np.degrees(np.arccos(np.clip((np.trace(est[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1)))
    assert rot_err < 2.0 and np.linalg.norm(est[:3, 3] - t[:3, 3]) < 0.05
    assert corr.weights.shape == (32, batch.patches.shape[2]) and float(corr.weights.max()) > 0
    assert res.inlier_mask.shape == (min(VERIFICATION, corr.weights.size),)  # scored on the heaviest only
    # under vmap over pairs: the same estimate
    stack = lambda x: jax.tree.map(lambda a: jnp.stack([a, a]), x)  # noqa: E731
    res2, _ = jax.vmap(lambda o, p, n: register_patches(o, p, n, cfg.data.fine_level, config))(
        stack(out), stack(jnp.asarray(batch.patches)), stack(jnp.asarray(batch.lengths)))
    np.testing.assert_allclose(np.asarray(res2.transform[1]), est, atol=1e-5)


def test_coarse_matches_are_the_best_dual_normalised_pairs_of_real_superpoints():
    rng = np.random.default_rng(0)
    ref, src = rng.normal(size=(6, 4)).astype(np.float32), rng.normal(size=(5, 4)).astype(np.float32)
    ref_mask, src_mask = np.arange(6) < 5, np.arange(5) < 4
    d2 = np.sum((ref[:, None] - src[None]) ** 2, axis=-1)
    s = np.where(ref_mask[:, None] & src_mask[None], np.exp(-d2), 0.0)
    dual = s / s.sum(1, keepdims=True).clip(1e-12) * (s / s.sum(0, keepdims=True).clip(1e-12))
    for normalised, score in ((True, dual), (False, s)):
        r, c, top = (np.asarray(x) for x in coarse_matches(jnp.asarray(ref), jnp.asarray(src), jnp.asarray(ref_mask),
                                                           jnp.asarray(src_mask), 7, normalised))
        order = np.argsort(-score.reshape(-1), kind="stable")[:7]
        np.testing.assert_array_equal(r * 5 + c, order)
        np.testing.assert_allclose(top, score.reshape(-1)[order], rtol=1e-4, atol=1e-7)
        assert np.all(ref_mask[r] & src_mask[c])  # 7 of the 20 real pairs: no padded superpoint
