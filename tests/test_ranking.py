"""Tests for vocal_jax.ranking: the principal direction against an independent PCA, rankings against scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from vocal_jax import ranking


def features_for(values: np.ndarray, rng: np.random.Generator, d: int = 16) -> np.ndarray:
    """Features whose dominant direction carries a monotone function of the values, plus noise."""
    axis = rng.normal(size=d)
    axis /= np.linalg.norm(axis)
    return 5.0 + np.outer(np.tanh(values), 4.0 * axis) + 0.3 * rng.normal(size=(values.size, d))


def test_principal_direction_matches_an_independent_pca() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=300)
    f = features_for(y, rng)
    mean, direction = ranking.fit_principal_direction(f, y)
    eigval, eigvec = np.linalg.eigh(np.cov(f, rowvar=False))
    top = eigvec[:, np.argmax(eigval)]
    np.testing.assert_allclose(mean, f.mean(axis=0))
    assert abs(abs(float(top @ direction)) - 1.0) < 1e-9
    assert stats.spearmanr((f - mean) @ direction, y).statistic > 0
    # Negated labels flip the sign, so the training correlation stays positive.
    _, flipped = ranking.fit_principal_direction(f, -y)
    np.testing.assert_allclose(flipped, -direction)


def test_rank_correlations_against_scipy() -> None:
    rng = np.random.default_rng(1)
    y_train, y_test = rng.normal(size=200), rng.normal(size=80)
    f_train = features_for(y_train, rng)
    mean, direction = ranking.fit_principal_direction(f_train, y_train)
    f_test = f_train[:80] + 0.5 * rng.normal(size=(80, f_train.shape[1]))
    got = ranking.rank_correlations(f_test, y_test, mean, direction)
    proj = (f_test - mean) @ direction
    assert got["spearman"] == pytest.approx(stats.spearmanr(proj, y_test).statistic, abs=1e-12)
    assert got["kendall"] == pytest.approx(stats.kendalltau(proj, y_test).statistic, abs=1e-12)
    good = ranking.rank_correlations(f_train, y_train, mean, direction)
    assert good["spearman"] > 0.9 and good["kendall"] > 0.7


def test_rank_correlations_undefined_cases_are_nan() -> None:
    rng = np.random.default_rng(2)
    f = rng.normal(size=(30, 4))
    mean, direction = ranking.fit_principal_direction(f, rng.normal(size=30))
    for values in (np.full(30, 0.25), np.arange(30.0)):
        feats = f if values[0] == 0.25 else np.tile(f[:1], (30, 1))  # constant labels, then constant features
        got = ranking.rank_correlations(feats, values, mean, direction)
        assert math.isnan(got["spearman"]) and math.isnan(got["kendall"])
    got = ranking.rank_correlations(f[:1], np.ones(1), mean, direction)
    assert math.isnan(got["spearman"])
    # Constant training labels: no correlation to sign by; the direction is still a unit PC.
    _, direction = ranking.fit_principal_direction(f, np.zeros(30))
    assert np.linalg.norm(direction) == pytest.approx(1.0) and direction[np.argmax(np.abs(direction))] > 0
    with pytest.raises(ValueError, match=r"features must be \(n, d\) and values \(n,\)"):
        ranking.rank_correlations(f, np.zeros(29), mean, direction)
