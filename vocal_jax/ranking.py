"""The feature ranking of paper Table 1 (docs/conventions.md §7).

Each head's features are read as one number, their projection on the first principal
component of the training split's features (:func:`fit_principal_direction`), and ranked
against the ground-truth DoF with Spearman's r_s and Kendall's r_k (:func:`rank_correlations`).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy import stats


def _rank_stats(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Spearman and Kendall (tau-b); NaN where undefined (n < 2 or a constant input)."""
    if x.shape[0] < 2:
        return math.nan, math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", stats.ConstantInputWarning)
        return float(stats.spearmanr(x, y).statistic), float(stats.kendalltau(x, y).statistic)


def _check_features(features: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(features, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if f.ndim != 2 or v.shape != (f.shape[0],):
        raise ValueError(f"features must be (n, d) and values (n,); got {f.shape} and {v.shape}")
    return f, v


def fit_principal_direction(train_features: np.ndarray, train_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First principal component of one head's training features, signed by the labels.

    The sign makes the training Spearman correlation between the projection and the DoF value
    positive (docs/conventions.md §7). Where that correlation is undefined or 0 (constant labels or features),
    the sign instead makes the component's largest-magnitude entry positive.

    Args:
      train_features: (n, d) features of the training split (n ≥ 2).
      train_values: (n,) the head's DoF value for each feature.

    Returns:
      ``mean`` (d,) and unit ``direction`` (d,); the 1-D reading is ``(f − mean) · direction``.

    >>> import numpy as np
    >>> y = np.linspace(-1.0, 1.0, 50)
    >>> f = np.stack([-3.0 * y, 0.1 * np.sin(7 * y)], axis=1)
    >>> mean, direction = fit_principal_direction(f, y)
    >>> np.round(direction, 2).tolist()
    [-1.0, -0.01]
    """
    f, v = _check_features(train_features, train_values)
    if f.shape[0] < 2:
        raise ValueError(f"need at least 2 training features to fit a direction; got {f.shape[0]}")
    mean = f.mean(axis=0)
    direction = np.linalg.svd(f - mean, full_matrices=False)[2][0]
    direction = direction * (1.0 if direction[np.argmax(np.abs(direction))] >= 0 else -1.0)
    rho, _ = _rank_stats((f - mean) @ direction, v)
    if rho < 0:  # False for NaN: the deterministic sign above stays.
        direction = -direction
    return mean, direction


def rank_correlations(features: np.ndarray, values: np.ndarray, mean: np.ndarray, direction: np.ndarray) -> dict[str, float]:
    """Spearman r_s and Kendall r_k (tau-b) between the DoF values and the 1-D feature reading.

    Args:
      features: (n, d) one head's features on one sequence.
      values: (n,) the ground-truth DoF value of each.
      mean, direction: (d,) from :func:`fit_principal_direction` on the training split.

    Returns:
      ``{"spearman": r_s, "kendall": r_k}``; NaN when undefined (n < 2, or the values or the
      projections are constant).

    >>> import numpy as np
    >>> f = np.arange(6.0).reshape(3, 2)
    >>> rank_correlations(f, np.array([1.0, 2.0, 3.0]), np.zeros(2), np.array([0.6, 0.8]))
    {'spearman': 1.0, 'kendall': 1.0}
    """
    f, v = _check_features(features, values)
    mean = np.asarray(mean, dtype=np.float64)
    direction = np.asarray(direction, dtype=np.float64)
    if mean.shape != (f.shape[1],) or direction.shape != (f.shape[1],):
        raise ValueError(f"mean and direction must be ({f.shape[1]},); got {mean.shape} and {direction.shape}")
    rho, tau = _rank_stats((f - mean) @ direction, v)
    return {"spearman": rho, "kendall": tau}
