"""Interest-point sampling: without replacement, proportional to the score, seeded; matching scores."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.registration.sampling import interest_scores, matching_scores, sample_indices


def test_without_replacement_and_seeded():
    scores = np.random.default_rng(0).uniform(size=1000)
    a = sample_indices(scores, 250, np.random.default_rng(7))
    b = sample_indices(scores, 250, np.random.default_rng(7))
    c = sample_indices(scores, 250, np.random.default_rng(8))
    assert len(np.unique(a)) == 250 and np.array_equal(a, b) and not np.array_equal(a, c)


def test_with_replacement_when_cloud_is_small():
    idx = sample_indices(np.ones(10), 40, np.random.default_rng(0))
    assert len(idx) == 40 and set(idx.tolist()) <= set(range(10))


def test_proportional_to_score():
    # points 0..9 have weight 9, the other 990 weight 0.01: expected share of draws from the heavy group
    scores = np.r_[np.full(10, 9.0), np.full(990, 0.01)]
    hits = sum(np.isin(sample_indices(scores, 1, np.random.default_rng(s)), np.arange(10)).sum() for s in range(2000))
    p_heavy = 90 / (90 + 9.9)
    assert hits / 2000 == pytest.approx(p_heavy, abs=0.03)


def test_zero_scores_never_drawn_while_positive_ones_remain():
    scores = np.zeros(100)
    scores[:30] = np.arange(1, 31)
    idx = sample_indices(scores, 30, np.random.default_rng(0))
    assert set(idx.tolist()) == set(range(30))
    idx = sample_indices(scores, 50, np.random.default_rng(0))  # fewer positives than draws
    assert len(np.unique(idx)) == 50 and set(range(30)) <= set(idx.tolist())
    assert len(np.unique(sample_indices(np.zeros(20), 20, np.random.default_rng(0)))) == 20  # all zero: uniform


def test_sampling_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="empty cloud"):
        sample_indices(np.zeros(0), 5, rng)
    with pytest.raises(ValueError, match="non-negative"):
        sample_indices(np.array([1.0, -1.0]), 1, rng)
    with pytest.raises(ValueError, match="NaN"):
        sample_indices(np.array([1.0, np.nan]), 1, rng)
    with pytest.raises(ValueError, match="positive"):
        sample_indices(np.ones(3), 0, rng)


def test_matching_and_interest_scores():
    a = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0]])
    b = np.array([[3.0, 0.0], [1.0, 1.0]])
    # best cosine per row of a: 1, 1/sqrt(2), 0 (vs [1,1]: -1/sqrt2; vs [3,0]: -1 -> max -1/sqrt2)
    expected = (np.array([1.0, 1 / np.sqrt(2), -1 / np.sqrt(2)]) + 1) / 2
    np.testing.assert_allclose(matching_scores(a, b), expected, rtol=1e-6)
    np.testing.assert_allclose(interest_scores(np.array([0.5, 1.0]), np.array([0.4, 0.2])), [0.2, 0.2])
    with pytest.raises(ValueError, match="same shape"):
        interest_scores(np.ones(2), np.ones(3))


def test_matching_scores_brute_force_with_padding():
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(1037, 8)), rng.normal(size=(301, 8)) - 3.0  # padding rows (zeros) must not count
    an = a / np.linalg.norm(a, axis=1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=1, keepdims=True)
    np.testing.assert_allclose(matching_scores(a, b, chunk=128), ((an @ bn.T).max(1) + 1) / 2, atol=1e-5)
