"""The "reference" grouping (lgr.reference): the reference layout's fine matching feeding LGR."""

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.registration.lgr.reference import register_reference
from tests.registration.conftest import lgr_config, perfect_outputs


def test_reference_estimator_recovers_the_pair_from_perfect_outputs():
    """The reference layout's estimator (coarse matching -> learnable OT with dustbin on the raw fine features ->
    mutual top-k -> LGR), on perfect features: the GT transform, every correspondence in a matched patch pair's
    slots, the same estimate under vmap over pairs."""
    out, batch, t, cfg = perfect_outputs(1)
    out = out._replace(fine_norms=4.0 * out.fine_mask)  # raw features of norm 4: a right match scores 4 / sqrt(16)
    patches, lengths = jnp.asarray(batch.patches), jnp.asarray(batch.lengths)
    config = lgr_config(grouping="reference", ot_alpha=1.0, num_coarse=32, topk=3, confidence=0.05,
                        acceptance_radius=0.1, ot_iters=50, refinements=5)
    res, corr = register_reference(out, patches, lengths, cfg.data.fine_level, config)
    assert bool(res.ok) and int(res.num_inliers) > 50
    est = np.asarray(res.transform)
    rot_err = np.degrees(np.arccos(np.clip((np.trace(est[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1)))
    assert rot_err < 2.0 and np.linalg.norm(est[:3, 3] - t[:3, 3]) < 0.05
    k = batch.patches.shape[2]
    assert corr.weights.shape == (32, 3 * k) and float(corr.weights.max()) > 0.5
    # a dustbin score above every match sends the mass to the dustbins: nothing passes the threshold
    none, _ = register_reference(out, patches, lengths, cfg.data.fine_level, config.replace(ot_alpha=50.0))
    assert not bool(none.ok)
    stack = lambda x: jax.tree.map(lambda a: jnp.stack([a, a]), x)  # noqa: E731
    res2, _ = jax.vmap(lambda o, p, n: register_reference(o, p, n, cfg.data.fine_level, config))(
        stack(out), stack(patches), stack(lengths))
    np.testing.assert_allclose(np.asarray(res2.transform[1]), est, atol=1e-5)
