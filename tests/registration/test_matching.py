"""JAX feature nearest neighbours against brute force; chunking / padding invariance; errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.registration.matching import feature_correspondences, nearest_neighbors


def brute_force(q, s):
    d = ((q[:, None, :].astype(np.float64) - s[None, :, :]) ** 2).sum(-1)
    return d.argmin(1), np.sqrt(d.min(1))


@pytest.mark.parametrize("chunk", [8, 64, 1024])
def test_nearest_neighbors_matches_brute_force(chunk):
    rng = np.random.default_rng(0)
    q, s = rng.normal(size=(203, 16)), rng.normal(size=(77, 16))
    idx, dist = nearest_neighbors(q, s, chunk=chunk)
    ref_idx, ref_dist = brute_force(q, s)
    assert np.array_equal(idx, ref_idx)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-4)


def test_padding_never_selected():
    # support rows padded with zeros must not win even when every real support row is far from the origin
    q = np.zeros((5, 3))
    s = np.full((3, 3), 10.0) + np.arange(3)[:, None]
    idx, dist = nearest_neighbors(q, s)
    assert np.all(idx == 0) and np.allclose(dist, np.sqrt(300.0), rtol=1e-5)


def test_mutual_filter_hand_case():
    src = np.array([[0.0], [1.0], [1.1], [5.0]])
    ref = np.array([[0.05], [1.08], [9.0]])
    corr = feature_correspondences(src, ref, mutual=False)
    assert corr.tolist() == [[0, 0], [1, 1], [2, 1], [3, 1]]
    mutual = feature_correspondences(src, ref, mutual=True)
    assert mutual.tolist() == [[0, 0], [2, 1]]  # ref 1's nearest src is 2; ref 2 (at 9) picks src 3, not mutual


def test_5000_by_5000_fits():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(5000, 32)).astype(np.float32)
    perm = rng.permutation(5000)
    corr = feature_correspondences(f[perm], f, mutual=True)
    assert len(corr) == 5000 and np.array_equal(corr[:, 1], perm)


def test_errors():
    with pytest.raises(ValueError, match="empty"):
        nearest_neighbors(np.zeros((0, 4)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="same D"):
        nearest_neighbors(np.zeros((2, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="query features contain NaN"):
        nearest_neighbors(np.full((2, 4), np.nan), np.zeros((3, 4)))


@pytest.mark.parametrize("axis", [0, 1, -1])
def test_first_argmax_equals_argmax_with_ties(axis):
    from gmonet_jax.registration.matching import first_argmax

    rng = np.random.default_rng(3)
    x = rng.integers(0, 6, size=(37, 53)).astype(np.float32)  # many ties: the first index must win
    x[5] = -3.0  # a constant row / column
    got = jax.jit(first_argmax, static_argnames="axis")(jnp.asarray(x), axis=axis)
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(got), np.argmax(x, axis=axis))
