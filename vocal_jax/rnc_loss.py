"""The Rank-N-Contrast (RNC) and SupRNC losses (docs/conventions.md §5), exact and vectorised.

For n features f_i with labels y_i, s_ij = sim(f_i, f_j) / τ and d_ij = dist(y_i, y_j):

    l_RNC = 1 / (n (n−1)) · Σ_i Σ_{j≠i} −log( exp(s_ij) / Σ_{k≠i, d_ik ≥ d_ij} exp(s_ik) )

Ties count: every k with d_ik = d_ij is in pair (i, j)'s denominator, j itself too. This is
the loss of Zha et al., "Rank-N-Contrast: Learning Continuous Representations for
Regression", NeurIPS 2023, whose PyTorch code loops over the n−1 positives (O(n³) work).

Algorithm, O(n² log n) time and O(n²) memory, no Python loop over rows:

1. Logits from the Gram matrix (one matmul, never an n×n×d difference tensor), the features
   first centred and scaled by a constant so that huge and tiny scales neither overflow nor
   underflow. A custom VJP gives the distances' closed-form gradient, 0 at zero distance.
2. The ranking (:mod:`vocal_jax.rank_contrast`): each row's label distances become sort keys,
   each row is argsorted once, and in that order the tie rule's denominators are reverse
   cumulative log-sum-exps, summed in one sweep, with a custom VJP that never differentiates
   through a scan.

Log-space throughout, so any logit range is exact (temperature 0.05 and huge features
included). Computation is in float32 at least (bf16 features are promoted; float64 stays
float64).
"""

from __future__ import annotations

import inspect
from typing import Any, Literal

import jax
import jax.numpy as jnp
from jax import lax

from vocal_jax import paper
from vocal_jax.rank_contrast import label_keys, ranked_contrast, sorted_ties

# The paper's τ and λ (docs/conventions.md §5), the defaults of both losses.
DEFAULT_TEMPERATURE = paper.TEMPERATURE
DEFAULT_L1_WEIGHT = paper.L1_WEIGHT
LABEL_DISTANCES: tuple[str, ...] = ("l1", "l2")
FEATURE_SIMILARITIES: tuple[str, ...] = ("l2", "cosine")
# n² memory: each (n, n) float32 array is 4 GiB at this n (the radix digit · 2^b + position
# also needs b ≤ 16 bits to leave a digit in a uint32).
MAX_ROWS = 1 << 15
# Gram-matrix squared distances below this many ulps of ‖a‖² + ‖b‖² are rounding noise of
# the Gram identity; they are set to exactly 0 so duplicated rows get distance 0 on any backend.
_GRAM_NOISE_ULPS = 8.0

LabelDistance = Literal["l1", "l2"]
FeatureSimilarity = Literal["l2", "cosine"]


def rnc_loss(
    features: jax.Array,
    labels: jax.Array,
    *,
    temperature: float | jax.Array = DEFAULT_TEMPERATURE,
    label_distance: LabelDistance = "l1",
    feature_similarity: FeatureSimilarity = "l2",
    where: jax.Array | None = None,
) -> jax.Array:
    r"""The Rank-N-Contrast loss (docs/conventions.md §5; Zha et al., NeurIPS 2023).

    .. math::
        l = \frac{1}{n(n-1)} \sum_i \sum_{j \ne i}
            -\log \frac{\exp s_{ij}}{\sum_{k \ne i,\ d_{ik} \ge d_{ij}} \exp s_{ik}}

    with s_ij = −‖f_i − f_j‖₂ / τ ("l2") or cos(f_i, f_j) / τ ("cosine"), and
    d_ij = Σ_c |y_ic − y_jc| ("l1") or ‖y_i − y_j‖₂ ("l2"). Every k whose d_ik equals d_ij
    is in the denominator of pair (i, j).

    Args:
      features: (n, d) rows, or the two-view layout (b, 2, d) meaning the n = 2b rows
        ``features[:, 0]`` then ``features[:, 1]``. Any float dtype; computed in float32 at
        least.
      labels: (n,) or (n, k) for (n, d) features; (b,) or (b, k) for (b, 2, d) features,
        each view taking its sample's label. Labels only order the pairs: no gradient.
      temperature: τ > 0.
      label_distance: "l1" (sum of absolute differences) or "l2" (Euclidean).
      feature_similarity: "l2" (negative Euclidean distance) or "cosine".
      where: optional boolean mask of valid rows, (n,), or (b,) per sample in the two-view
        layout. Masked rows are neither anchors nor positives nor in any denominator, and
        the mean is over the m valid rows' m(m−1) pairs; m < 2 gives 0 with zero gradient.

    Returns:
      The scalar loss, float32 (float64 for float64 input).

    Raises:
      ValueError: for shapes that do not match, an unknown option, a non-positive
        temperature, or more than ``MAX_ROWS`` rows.

    >>> import jax, jax.numpy as jnp
    >>> f = jnp.array([[0.0], [1.0], [3.0]])
    >>> y = jnp.array([0.0, 1.0, 3.0])
    >>> round(float(jax.jit(rnc_loss)(f, y)), 6)  # (log(1+e⁻¹) + 2·log(1+e^-½)) / 6
    0.210236
    """
    feats, labs, valid = _flatten_layout(features, labels, where, name="rnc_loss")
    _check_options(temperature, label_distance, feature_similarity, name="rnc_loss")
    return _rnc_flat(
        feats, labs, valid, jnp.asarray(temperature),
        label_distance=label_distance, feature_similarity=feature_similarity,
    )


def sup_rnc_loss(
    features: jax.Array,
    predictions: jax.Array,
    labels: jax.Array,
    *,
    temperature: float | jax.Array = DEFAULT_TEMPERATURE,
    weight: float | jax.Array = DEFAULT_L1_WEIGHT,
    label_distance: LabelDistance = "l1",
    feature_similarity: FeatureSimilarity = "l2",
    where: jax.Array | None = None,
) -> jax.Array:
    r"""L_SupRNC = l_RNC + λ · mean |ŷ − y| (docs/conventions.md §5; Zha et al., NeurIPS 2023).

    Args:
      features: (n, d) or (b, 2, d), as in :func:`rnc_loss`.
      predictions: the decoder's outputs in the features' row layout: (n,) or (n, k) for
        (n, d) features, (b, 2) or (b, 2, k) for (b, 2, d) features.
      labels: (n,) / (n, k), or (b,) / (b, k) in the two-view layout.
      temperature: τ of the RNC term.
      weight: λ, the weight of the L1 term.
      label_distance: as in :func:`rnc_loss`.
      feature_similarity: as in :func:`rnc_loss`.
      where: optional mask of valid rows, as in :func:`rnc_loss`; the L1 mean is over the
        valid rows' entries (0 when none is valid).

    Returns:
      The scalar loss; :func:`sup_rnc_terms` gives its two terms too.

    >>> import jax, jax.numpy as jnp
    >>> f = jnp.array([[0.0], [1.0], [3.0]])
    >>> y = jnp.array([0.0, 1.0, 3.0])
    >>> loss = jax.jit(sup_rnc_loss)(f, y + 0.5, y)  # RNC + 2.0 · 0.5
    >>> round(float(loss), 6)
    1.210236
    """
    return _sup_rnc(features, predictions, labels, temperature, weight, label_distance, feature_similarity, where)["loss"]


def sup_rnc_terms(features: jax.Array, predictions: jax.Array, labels: jax.Array, **options: Any) -> dict[str, jax.Array]:
    """:func:`sup_rnc_loss` and its two terms, for logging: ``{"rnc", "l1", "loss"}``.

    Takes exactly :func:`sup_rnc_loss`'s arguments and keyword options (same defaults);
    ``loss = rnc + weight · l1``, each a scalar.

    >>> import jax.numpy as jnp
    >>> t = sup_rnc_terms(jnp.array([[0.0], [1.0], [3.0]]), jnp.array([0.5, 1.5, 3.5]), jnp.array([0.0, 1.0, 3.0]))
    >>> [round(float(t[k]), 6) for k in ("rnc", "l1", "loss")]
    [0.210236, 0.5, 1.210236]
    """
    bound = inspect.signature(sup_rnc_loss).bind(features, predictions, labels, **options)
    bound.apply_defaults()
    return _sup_rnc(*bound.arguments.values())


def _sup_rnc(
    features: jax.Array, predictions: jax.Array, labels: jax.Array, temperature: float | jax.Array, weight: float | jax.Array,
    label_distance: LabelDistance, feature_similarity: FeatureSimilarity, where: jax.Array | None,
) -> dict[str, jax.Array]:
    feats, labs, valid = _flatten_layout(features, labels, where, name="sup_rnc_loss")
    _check_options(temperature, label_distance, feature_similarity, name="sup_rnc_loss")
    preds = _flatten_predictions(jnp.asarray(predictions), jnp.asarray(features).ndim, labs.shape)
    rnc = _rnc_flat(feats, labs, valid, jnp.asarray(temperature), label_distance=label_distance, feature_similarity=feature_similarity)
    l1 = _masked_l1(preds, labs, valid)
    return {"rnc": rnc, "l1": l1, "loss": rnc + jnp.asarray(weight) * l1}


def _check_options(temperature: object, label_distance: str, feature_similarity: str, *, name: str) -> None:
    if label_distance not in LABEL_DISTANCES:
        raise ValueError(f"{name}: label_distance must be one of {LABEL_DISTANCES}; got {label_distance!r}")
    if feature_similarity not in FEATURE_SIMILARITIES:
        raise ValueError(
            f"{name}: feature_similarity must be one of {FEATURE_SIMILARITIES}; got {feature_similarity!r}"
        )
    if isinstance(temperature, (int, float)) and not temperature > 0:
        raise ValueError(f"{name}: temperature must be > 0; got {temperature!r}")


def _flatten_layout(
    features: jax.Array, labels: jax.Array, where: jax.Array | None, *, name: str
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Checks shapes; returns (n, d) features, (n, k) labels and an (n,) bool mask."""
    features, labels = jnp.asarray(features), jnp.asarray(labels)
    if features.ndim == 3 and features.shape[1] == 2:
        b = features.shape[0]
        if labels.ndim not in (1, 2) or labels.shape[0] != b:
            raise ValueError(
                f"{name}: two-view features {features.shape} need labels (b,) or (b, k) with b = {b}; "
                f"got {labels.shape}"
            )
        features = jnp.concatenate([features[:, 0], features[:, 1]], axis=0)
        labels = jnp.concatenate([labels, labels], axis=0)
        if where is not None and jnp.shape(where) == (b,):
            where = jnp.concatenate([where, where], axis=0)
    elif features.ndim == 2:
        if labels.ndim not in (1, 2) or labels.shape[0] != features.shape[0]:
            raise ValueError(
                f"{name}: features {features.shape} need labels (n,) or (n, k) with n = {features.shape[0]}; "
                f"got {labels.shape}"
            )
    else:
        raise ValueError(f"{name}: features must be (n, d) or (b, 2, d); got shape {features.shape}")
    n = features.shape[0]
    if n > MAX_ROWS:
        raise ValueError(f"{name}: at most {MAX_ROWS} rows (the loss holds several n×n arrays); got n = {n}")
    if where is None:
        valid = jnp.ones((n,), dtype=bool)
    else:
        valid = jnp.asarray(where)
        if valid.shape != (n,):
            raise ValueError(f"{name}: where must be a ({n},) mask of rows; got shape {valid.shape}")
        valid = valid.astype(bool)
    if labels.ndim == 1:
        labels = labels[:, None]
    return features, labels, valid


def _flatten_predictions(predictions: jax.Array, feature_ndim: int, label_shape: tuple[int, ...]) -> jax.Array:
    """Predictions in the flat (n, k) layout of the labels."""
    if feature_ndim == 3:
        if predictions.ndim < 2 or predictions.shape[1] != 2:
            raise ValueError(f"sup_rnc_loss: two-view predictions must be (b, 2) or (b, 2, k); got {predictions.shape}")
        predictions = jnp.concatenate([predictions[:, 0], predictions[:, 1]], axis=0)
    if predictions.ndim == 1:
        predictions = predictions[:, None]
    if predictions.shape != label_shape:
        raise ValueError(
            f"sup_rnc_loss: predictions must match the labels, (n,) or (n, k) = {label_shape}; "
            f"got {predictions.shape} after flattening the views"
        )
    return predictions


def _masked_l1(predictions: jax.Array, labels: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean |prediction − label| over the valid rows' entries, in float32 at least."""
    dtype = jnp.promote_types(jnp.promote_types(predictions.dtype, labels.dtype), jnp.float32)
    err = jnp.abs(predictions.astype(dtype) - labels.astype(dtype))
    err = jnp.where(valid[:, None], err, 0.0)
    count = jnp.sum(valid) * predictions.shape[1]
    return jnp.sum(err) / jnp.maximum(count, 1).astype(dtype)


@jax.jit(static_argnames=("label_distance", "feature_similarity"))
def _rnc_flat(
    features: jax.Array,
    labels: jax.Array,
    valid: jax.Array,
    temperature: jax.Array,
    *,
    label_distance: str,
    feature_similarity: str,
) -> jax.Array:
    """RNC on (n, d) features, (n, k) labels and an (n,) mask, all shapes already checked."""
    logits = _pair_logits(features, valid, temperature, feature_similarity)
    perm, first, real = sorted_ties(label_keys(lax.stop_gradient(labels), valid, label_distance))
    per_row = ranked_contrast(logits, perm, first, real)
    m = jnp.sum(valid).astype(logits.dtype)
    pairs = m * (m - 1.0)
    return jnp.where(pairs > 0, jnp.sum(per_row) / jnp.maximum(pairs, 1.0), 0.0)


def _pair_logits(features: jax.Array, valid: jax.Array, temperature: jax.Array, similarity: str) -> jax.Array:
    """(n, n) logits s_ij, finite everywhere (the diagonal and masked rows included)."""
    dtype = jnp.promote_types(features.dtype, jnp.float32)
    f = jnp.where(valid[:, None], features.astype(dtype), 0.0)
    if similarity == "l2":
        # Distances ignore a translation: centring on the valid rows' mean keeps the Gram
        # identity well conditioned for non-negative (post-ReLU) features.
        count = jnp.maximum(jnp.sum(valid), 1).astype(dtype)
        f = f - lax.stop_gradient(jnp.sum(f, axis=0) / count)
        f = jnp.where(valid[:, None], f, 0.0)
    # A constant scale (no gradient) keeps ‖f‖² finite and normal for huge or tiny features;
    # scale · ‖(a − b) / scale‖ has the exact gradient of ‖a − b‖.
    scale = lax.stop_gradient(jnp.max(jnp.abs(f)))
    scale = jnp.where(scale > 0, scale, 1.0)
    g = f / scale
    if similarity == "cosine":
        sq = jnp.sum(g * g, axis=-1, keepdims=True)  # zero rows get cosine 0, gradient 0
        g = jnp.where(sq > 0, g * lax.rsqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
        return jnp.matmul(g, g.T, precision=lax.Precision.HIGHEST) / temperature.astype(dtype)
    return -(scale * _pairwise_distances(g)) / temperature.astype(dtype)


@jax.custom_vjp
def _pairwise_distances(g: jax.Array) -> jax.Array:
    """(n, n) Euclidean distances of the rows of (n, d) ``g`` through the Gram matrix.

    The custom VJP is the closed form Σ_j H_ij (g_i − g_j), H = (C + Cᵀ) / dist, zero where
    dist = 0 (the subgradient 0 at coincident rows, so never NaN): one matmul, about half of
    what autodiff through the Gram identity costs.
    """
    return _pairwise_distances_fwd(g)[0]


def _pairwise_distances_fwd(g: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    gram = jnp.matmul(g, g.T, precision=lax.Precision.HIGHEST)
    sq_norm = jnp.diagonal(gram)
    norm_sum = sq_norm[:, None] + sq_norm[None, :]
    sq = norm_sum - 2.0 * gram
    sq = jnp.where(sq > _GRAM_NOISE_ULPS * jnp.finfo(g.dtype).eps * norm_sum, sq, 0.0)
    dist = jnp.sqrt(sq)
    return dist, (g, dist)


def _pairwise_distances_bwd(residuals: tuple[jax.Array, jax.Array], cot: jax.Array) -> tuple[jax.Array]:
    g, dist = residuals
    positive = dist > 0
    h = jnp.where(positive, (cot + cot.T) / jnp.where(positive, dist, 1.0), 0.0)
    return (g * jnp.sum(h, axis=1, keepdims=True) - jnp.matmul(h, g, precision=lax.Precision.HIGHEST),)


_pairwise_distances.defvjp(_pairwise_distances_fwd, _pairwise_distances_bwd)
