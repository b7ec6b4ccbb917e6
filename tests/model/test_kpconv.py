"""KPConv op, kernel points, masked GroupNorm and max-pool against naive numpy loops."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax.model import kpconv as kp


def test_kernel_points_deterministic_and_spread():
    a = kp.kernel_points(15, 0.5, seed=0)
    b = kp.kernel_points(15, 0.5, seed=0)
    c = kp.kernel_points(15, 0.5, seed=1)
    assert a.shape == (15, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    np.testing.assert_array_equal(a[0], 0.0)
    r = np.linalg.norm(a, axis=1)
    assert r.max() <= 0.5 * kp.KERNEL_SHELL + 1e-6
    d = np.linalg.norm(a[:, None] - a[None], axis=-1) + np.eye(15)
    # 15 repelling points: the closest pair is far from collapsing (a random draw gives ~0.05)
    assert d.min() > 0.4 * 0.5 * kp.KERNEL_SHELL


def _naive_kpconv(w, kpts, sigma, q, s, nb, s_len, f):
    m, h = nb.shape
    out = np.zeros((m, w.shape[2]))
    for i in range(m):
        count = 0
        for j in nb[i]:
            if j >= s_len:
                continue
            count += 1
            for k in range(len(kpts)):
                infl = max(0.0, 1.0 - np.linalg.norm(s[j] - q[i] - kpts[k]) / sigma)
                out[i] += infl * f[j] @ w[k]
        out[i] /= max(count, 1)
    return out


def test_kpconv_matches_naive_loop():
    rng = np.random.default_rng(0)
    n_real, n_pad, m, h, cin, cout, ksz = 30, 36, 12, 7, 5, 4, 15
    radius, sigma = 0.4, 0.3
    s = np.zeros((n_pad, 3), np.float32)
    s[:n_real] = rng.uniform(0, 1, (n_real, 3))
    s[n_real:] = 5.0  # garbage in padding rows must not matter
    f = rng.normal(size=(n_pad, cin)).astype(np.float32)
    q = rng.uniform(0, 1, (m, 3)).astype(np.float32)
    nb = rng.integers(0, n_real, size=(m, h)).astype(np.int32)
    nb[::2, 4:] = n_real  # shadow padding
    nb[3, :] = n_real  # a query with no neighbour
    nb[5, -1] = n_pad + 3  # beyond the budget still counts as padding
    kpts = kp.kernel_points(ksz, radius, 0)
    w = rng.normal(size=(ksz, cin, cout)).astype(np.float32)
    got = kp.kpconv(jnp.asarray(w), jnp.asarray(kpts), sigma, q, s, nb, jnp.int32(n_real), f)
    want = _naive_kpconv(w, kpts, sigma, q, s, nb, n_real, f)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got)[3], 0.0)
    assert np.abs(want).max() > 0.1  # the check is not vacuous


def test_max_pool_and_group_norm_against_numpy():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(10, 6)).astype(np.float32)
    nb = rng.integers(0, 8, size=(4, 3)).astype(np.int32)
    nb[1, 1:] = 8
    nb[2] = 8
    got = np.asarray(kp.max_pool(f, nb, jnp.int32(8)))
    for i in range(4):
        v = [j for j in nb[i] if j < 8]
        want = f[v].max(0) if v else np.zeros(6)
        np.testing.assert_allclose(got[i], want)

    x = rng.normal(size=(2, 9, 8)).astype(np.float32)
    mask = np.zeros((2, 9), bool)
    mask[0, :7] = True
    mask[1, :4] = True
    p = {"scale": jnp.asarray(rng.normal(size=8), jnp.float32), "bias": jnp.asarray(rng.normal(size=8), jnp.float32)}
    got = np.asarray(kp.group_norm(p, x, mask, 4))
    real = np.concatenate([x[0, :7], x[1, :4]])  # (11, 8) both clouds together
    g = real.reshape(11, 4, 2)
    mean = g.mean(axis=(0, 2), keepdims=True)
    var = g.var(axis=(0, 2), keepdims=True)
    want = ((g - mean) / np.sqrt(var + kp.NORM_EPS)).reshape(11, 8) * np.asarray(p["scale"]) + np.asarray(p["bias"])
    np.testing.assert_allclose(np.concatenate([got[0, :7], got[1, :4]]), want, rtol=1e-4, atol=1e-5)
    assert np.all(got[~mask] == 0)
    with pytest.raises(ValueError, match="divisible"):
        kp.group_norm(p, x, mask, 3)


@pytest.mark.parametrize("conventions", ["masked", "reference"])
def test_max_pool_gradient_goes_to_each_winner_as_a_naive_loop_says(conventions):
    """max_pool's own VJP (an (M, C) scatter to the winning support row) against a loop over rows and channels;
    rows without a valid neighbour and, with the reference's zero padding, padding that wins get nothing."""
    rng = np.random.default_rng(4)
    n, m, h, c, length = 30, 12, 5, 4, 26
    f = rng.normal(size=(n, c)).astype(np.float32)
    nb = rng.integers(0, n + 1, size=(m, h)).astype(np.int32)  # n: the shadow row; >= length: padding
    nb[3] = n  # no valid neighbour
    nb[5] = [0, 1, n, n, n]
    f[[0, 1]] = -np.abs(f[[0, 1]])  # row 5's real neighbours below 0: the reference's zero padding wins
    w = rng.normal(size=(m, c)).astype(np.float32)
    grad = np.asarray(jax.grad(lambda x: jnp.sum(w * kp.max_pool(x, jnp.asarray(nb), jnp.int32(length),
                                                                   conventions)))(jnp.asarray(f)))
    want = np.zeros_like(f)
    for i in range(m):
        real = [j for j in nb[i] if j < length]
        for ch in range(c):
            if not real:
                continue
            best = max(real, key=lambda j: f[j, ch])
            if conventions == "reference" and len(real) < h and f[best, ch] < 0:
                continue  # a padding column (0) won
            want[best, ch] += w[i, ch]
    np.testing.assert_allclose(grad, want, rtol=1e-6, atol=1e-6)
    assert np.abs(want).max() > 0.1
