"""The ranking half of the Rank-N-Contrast loss: the tie rule's denominators, exact, with their VJP.

:mod:`vocal_jax.rnc_loss` builds the (n, n) logits s_ij from the features; this module turns
the labels into each anchor's order of its other rows and sums the ranked contrast

    Σ_{j≠i} −log( exp(s_ij) / Σ_{k≠i, d_ik ≥ d_ij} exp(s_ik) )

for every anchor i (docs/conventions.md §5: ties count, j itself is in its denominator):

1. :func:`label_keys`: each row's label distances as unsigned sort keys (the bit pattern of a
   non-negative float orders like the float); the anchor itself and masked rows get
   :data:`EXCLUDED_KEY`, below every real distance, so they fall outside every denominator.
2. :func:`row_argsort`: each row argsorted once by an LSD radix sort of two one-operand uint32
   sorts of ``digit · 2^b + position`` (a one-operand integer sort is several times faster on
   CPU than a sort carrying a payload); equal distances end up side by side, and
   :func:`sorted_ties` marks where each tie group starts.
3. :func:`ranked_contrast`: in that order the denominator of pair (i, j) is the reverse
   cumulative log-sum-exp of row i read at the first position of j's tie group; a row's sum is
   Σ_groups size · tail − Σ s, computed in one sweep. Its custom VJP is a forward cumulative
   log-sum-exp over the tie groups, so the backward pass never differentiates through a scan;
   one scatter puts it back in place.

On CPU the sweeps are sequential ``lax.scan``s vectorised across rows; on accelerators they are
parallel prefix scans (``lax.platform_dependent`` chooses). Log-space throughout, so any logit
range is exact.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

EXCLUDED_KEY = 0
"""Sort key of the anchor itself and of masked rows: below every real distance's key."""
_SORT_BLOCKS = 4  # row blocks sorted as independent operations (see _sort_rows)


def label_keys(labels: jax.Array, valid: jax.Array, distance: str) -> jax.Array:
    """(n, n) unsigned sort keys of d_ij: 0 on the diagonal and for masked rows or columns.

    A non-negative float's bit pattern, read as an unsigned integer, orders like the float;
    one is added so that 0 stays free for the excluded pairs. "l2" keys the squared
    distance: the same order and the same ties as the distance.
    """
    dtype = jnp.promote_types(labels.dtype, jnp.float32)
    y = labels.astype(dtype)
    d = jnp.zeros((y.shape[0], y.shape[0]), dtype)
    for c in range(y.shape[1]):  # label components (k is small): keeps memory at n², not n²·k
        diff = y[:, None, c] - y[None, :, c]
        d = d + (jnp.abs(diff) if distance == "l1" else diff * diff)
    uint = jnp.uint64 if dtype == jnp.float64 else jnp.uint32
    n = y.shape[0]
    keep = valid[:, None] & valid[None, :] & ~jnp.eye(n, dtype=bool)
    return jnp.where(keep, lax.bitcast_convert_type(d, uint) + 1, jnp.asarray(EXCLUDED_KEY, uint))


def take_rows(a: jax.Array, idx: jax.Array) -> jax.Array:
    """``take_along_axis(a, idx, axis=1)`` for (n, n) arrays, as one flat gather (faster on CPU)."""
    rows, cols = idx.shape
    flat = idx + cols * lax.broadcasted_iota(jnp.int32, idx.shape, 0)
    return a.reshape(-1)[flat.reshape(-1)].reshape(rows, cols)


def row_argsort(keys: jax.Array) -> jax.Array:
    """Stable argsort of each row of (n, n) unsigned keys: an LSD radix sort of sorts.

    Each pass sorts one uint32 of ``digit · 2^b + position``, a one-operand integer sort
    (several times faster on CPU than a sort carrying a payload); positions from the previous
    pass break the ties, which keeps the passes stable.

    >>> import numpy as np
    >>> keys = label_keys(jnp.asarray([[0.0], [2.0], [1.0], [2.0]]), jnp.ones(4, bool), "l1")
    >>> np.asarray(row_argsort(keys)[0])  # anchor 0: itself (key 0), then rows 2, 1, 3 (tied)
    array([0, 2, 1, 3], dtype=int32)
    """
    n = keys.shape[-1]
    bits = max(1, (n - 1).bit_length())  # of a column index in [0, n)
    width = 32 - bits
    low = jnp.uint32((1 << bits) - 1)
    pos = lax.broadcasted_iota(jnp.uint32, keys.shape, 1)
    order = None
    for shift in range(0, 8 * keys.dtype.itemsize, width):  # 2 passes for 32-bit keys, 3 for 64
        digit = ((keys >> shift) & ((1 << width) - 1)).astype(jnp.uint32)
        if order is not None:
            digit = take_rows(digit, order)
        step = (_sort_rows((digit << bits) | pos) & low).astype(jnp.int32)
        order = step if order is None else take_rows(order, step)
    return order


def sorted_ties(keys: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Each row's order of its (n, n) keys and its tie groups, as :func:`ranked_contrast` reads them.

    Returns:
      ``(perm, first, real)``: ``perm`` (n, n) row-major, :func:`row_argsort`'s order; ``first``
      and ``real`` (n, n) positions-major (``[p, i]``): whether sorted position p of row i starts
      a tie group, and whether its pair is real (its key is not :data:`EXCLUDED_KEY`).
    """
    perm = row_argsort(keys)
    sorted_keys = take_rows(keys, perm)
    starts = sorted_keys[:, 1:] != sorted_keys[:, :-1]
    first = jnp.concatenate([jnp.ones_like(starts, shape=(starts.shape[0], 1)), starts], axis=1)
    # The scans run positions-major, (position, row): each sequential step then reads one
    # contiguous row. Gathers stay row-major, where they are cache-friendly.
    return perm, first.T, (sorted_keys != EXCLUDED_KEY).T


def _sort_rows(x: jax.Array) -> jax.Array:
    """``jnp.sort(x, axis=-1)`` as independent sorts of row blocks. One XLA sort runs on one
    CPU core; the CPU runtime runs independent operations concurrently, so blocks use both."""
    bounds = [round(k * x.shape[0] / _SORT_BLOCKS) for k in range(_SORT_BLOCKS + 1)]
    blocks = [jnp.sort(x[lo:hi], axis=-1) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
    return blocks[0] if len(blocks) == 1 else jnp.concatenate(blocks, axis=0)


@jax.custom_vjp
def ranked_contrast(logits: jax.Array, perm: jax.Array, first: jax.Array, real: jax.Array) -> jax.Array:
    """Per anchor row, Σ_j −log(exp s_ij / Σ_{k: d_ik ≥ d_ij} exp s_ik) over the real pairs.

    Args:
      logits: (n, n) s_ij.
      perm: (n, n) ``perm[i, p]``: row i's column at sorted position p (ascending label
        distance, ties side by side).
      first: (n, n) positions-major, ``first[p, i]``: whether p starts a tie group of row i.
      real: (n, n) positions-major: whether the pair is real (not the anchor, not masked).

    Returns:
      (n,) the rows' sums.
    """
    return _ranked_contrast_fwd(logits, perm, first, real)[0]


Residuals = tuple[jax.Array, jax.Array, jax.Array, jax.Array]


def _ranked_contrast_fwd(
    logits: jax.Array, perm: jax.Array, first: jax.Array, real: jax.Array
) -> tuple[jax.Array, Residuals]:
    # A row shift leaves every term unchanged and keeps the exponents of the backward ≤ 0.
    shifted = take_rows(logits - lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True)), perm).T
    per_row, log_weight = lax.platform_dependent(
        shifted, first, real, cpu=_contrast_sequential, default=_contrast_parallel
    )
    return per_row, (shifted, log_weight, perm, real)


def _ranked_contrast_bwd(residuals: Residuals, g: jax.Array) -> tuple[jax.Array, None, None, None]:
    shifted, log_weight, perm, real = residuals
    grad_sorted = lax.platform_dependent(
        shifted, log_weight, real, cpu=_share_sequential, default=_share_parallel
    )
    # One flat scatter (each (row, column) once): under vmap much faster than a 2-D index scatter.
    n = perm.shape[0]
    flat = (perm + n * lax.broadcasted_iota(jnp.int32, perm.shape, 0)).reshape(-1)
    grad = jnp.zeros(n * n, grad_sorted.dtype).at[flat].set((grad_sorted * g[None, :]).T.reshape(-1), unique_indices=True)
    return grad.reshape(n, n), None, None, None


ranked_contrast.defvjp(_ranked_contrast_fwd, _ranked_contrast_bwd)

# The two passes, over the sorted positions p (axis 0; rows on axis 1). With
# tail_p = log Σ_{q ≥ p} exp s_q and size_g the number of real pairs in the tie group that
# starts at g, a row's sum is Σ_g size_g · tail_g − Σ_real s, and its gradient is
# ∂/∂s_q = Σ_{g ≤ q} size_g · exp(s_q − tail_g) − real_q: a forward cumulative LSE of
# log_weight_g = log size_g − tail_g. Two implementations of each: on CPU a sequential
# ``lax.scan`` over the positions, vectorised across rows, fuses each pass into one sweep and is
# several times faster than a parallel prefix scan (``lax.cumlogsumexp`` even lowers to an
# O(n²) reduce-window there); on accelerators the parallel scans avoid n serial steps.


def _contrast_sequential(s: jax.Array, first: jax.Array, real: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Row sums and log-weights in one reverse sweep over the sorted positions."""

    def step(carry: tuple[jax.Array, ...], position: tuple[jax.Array, ...]) -> tuple[tuple[jax.Array, ...], jax.Array]:
        tail, count, total = carry
        s_p, first_p, real_p = position
        tail = jnp.logaddexp(tail, s_p)
        count = count + real_p.astype(s_p.dtype)
        size = jnp.where(first_p, count, 0.0)
        total = total + size * tail - jnp.where(real_p, s_p, 0.0)
        log_weight = jnp.where(size > 0, jnp.log(jnp.maximum(size, 1.0)) - tail, -jnp.inf)
        return (tail, jnp.where(first_p, 0.0, count), total), log_weight

    # "_like": inside shard_map the carry must vary over the same mesh axes as the data.
    zero = jnp.zeros_like(s[0])
    (_, _, total), log_weight = lax.scan(step, (zero - jnp.inf, zero, zero), (s, first, real), reverse=True)
    return total, log_weight


def _contrast_parallel(s: jax.Array, first: jax.Array, real: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`_contrast_sequential` with parallel prefix scans."""
    n = s.shape[0]
    tail = lax.associative_scan(jnp.logaddexp, s, reverse=True, axis=0)
    pos = lax.broadcasted_iota(jnp.int32, s.shape, 0)
    later_firsts = jnp.concatenate([jnp.where(first, pos, n)[1:], jnp.full_like(pos[:1], n)], axis=0)
    size = lax.associative_scan(jnp.minimum, later_firsts, reverse=True, axis=0) - pos
    size = jnp.where(first & real, size, 0).astype(s.dtype)
    total = jnp.sum(size * tail - jnp.where(real, s, 0.0), axis=0)
    log_weight = jnp.where(size > 0, jnp.log(jnp.maximum(size, 1.0)) - tail, -jnp.inf)
    return total, log_weight


def _share_from_cumulative(s: jax.Array, cum: jax.Array, real: jax.Array, n: int) -> jax.Array:
    # The share is at most the number of pairs n; the clamp only matters where rounding at
    # huge logit scales (|s| ~ 1e20) would otherwise give exp(large) = inf.
    share = jnp.exp(jnp.minimum(s + cum, math.log(n)))
    return jnp.where(real, share - 1.0, 0.0)


def _share_sequential(s: jax.Array, log_weight: jax.Array, real: jax.Array) -> jax.Array:
    """∂(row sum)/∂s at each sorted position, in one forward sweep."""

    def step(cum: jax.Array, position: tuple[jax.Array, ...]) -> tuple[jax.Array, jax.Array]:
        s_p, log_weight_p, real_p = position
        cum = jnp.logaddexp(cum, log_weight_p)
        return cum, _share_from_cumulative(s_p, cum, real_p, s.shape[0])

    return lax.scan(step, jnp.full_like(s[0], -jnp.inf), (s, log_weight, real))[1]


def _share_parallel(s: jax.Array, log_weight: jax.Array, real: jax.Array) -> jax.Array:
    """:func:`_share_sequential` with a parallel prefix scan."""
    cum = lax.associative_scan(jnp.logaddexp, log_weight, axis=0)
    return _share_from_cumulative(s, cum, real, s.shape[0])
