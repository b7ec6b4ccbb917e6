import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.solvers import costs
from tests.solvers.helpers import cdist


def test_affinities_match_numpy_and_masks():
    rng = np.random.default_rng(0)
    f, x, o = rng.normal(size=(7, 5)), rng.normal(size=(7, 3)), rng.uniform(size=7)
    g = rng.normal(size=(6, 5))
    mask = np.array([1, 1, 1, 0, 1, 1, 0], bool)
    mq = np.array([1, 0, 1, 1, 1, 1], bool)
    c = np.asarray(costs.intra_affinity(jnp.asarray(f), jnp.asarray(x), 0.3, jnp.asarray(o), jnp.asarray(mask)))
    ref = cdist(f, f) + 0.3 * o[:, None] * o[None, :] * cdist(x, x)
    ref[~mask] = 0
    ref[:, ~mask] = 0
    np.testing.assert_allclose(c, ref, atol=1e-5)
    c2 = np.asarray(costs.intra_affinity(jnp.asarray(f), jnp.asarray(x), 0.3))  # FGMO form: no overlap factor
    np.testing.assert_allclose(c2, cdist(f, f) + 0.3 * cdist(x, x), atol=1e-5)
    cpq = np.asarray(costs.inter_affinity(jnp.asarray(f), jnp.asarray(g), jnp.asarray(mask), jnp.asarray(mq)))
    ref = cdist(f, g)
    ref[~mask] = 0
    ref[:, ~mq] = 0
    np.testing.assert_allclose(cpq, ref, atol=1e-5)


def test_distance_gradient_finite_at_coincident_points():
    x = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    g = jax.grad(lambda a: jnp.sum(costs.intra_affinity(a, a, 0.5)))(x)
    assert np.all(np.isfinite(np.asarray(g)))
    # d/dx2 of 2 * 1.5 * (|x2 - x0| + |x2 - x1|) = 3 * 2 * x2 / |x2|
    np.testing.assert_allclose(np.asarray(g[2]), 6 * np.array([1, 2, 2]) / 3.0, rtol=1e-5)
