"""The ranking half of RNC (:mod:`vocal_jax.rank_contrast`): sort keys, the row argsort and the
ranked contrast against direct loops; the CPU and accelerator passes agree."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vocal_jax import rank_contrast


def test_label_keys_order_like_the_distances_and_exclude_the_anchor_and_masked_rows() -> None:
    rng = np.random.default_rng(1)
    labels = rng.normal(size=(9, 2)).astype(np.float32)
    labels[4] = labels[2]  # a tie
    valid = np.ones(9, bool)
    valid[7] = False
    for distance in ("l1", "l2"):
        keys = np.asarray(rank_contrast.label_keys(jnp.asarray(labels), jnp.asarray(valid), distance))
        diff = labels[:, None] - labels[None]
        d = np.abs(diff).sum(-1) if distance == "l1" else (diff * diff).sum(-1)
        keep = valid[:, None] & valid[None] & ~np.eye(9, dtype=bool)
        assert np.all(keys[~keep] == rank_contrast.EXCLUDED_KEY)
        assert np.all(keys[keep] > rank_contrast.EXCLUDED_KEY)
        for i in np.flatnonzero(valid):
            cols = np.flatnonzero(keep[i])
            # Same order and the same ties as the float distances (float32 rounding of d aside).
            np.testing.assert_array_equal(np.sign(keys[i, cols][:, None].astype(np.int64) - keys[i, cols][None]), np.sign(d[i, cols][:, None] - d[i, cols][None]))


def test_ranked_contrast_is_the_tie_rule_summed_per_anchor() -> None:
    rng = np.random.default_rng(2)
    n = 12
    logits = rng.normal(size=(n, n)).astype(np.float32) * 3
    labels = rng.integers(0, 4, size=(n, 1)).astype(np.float32)  # many ties
    valid = np.ones(n, bool)
    valid[5] = False
    keys = rank_contrast.label_keys(jnp.asarray(labels), jnp.asarray(valid), "l1")
    got = np.asarray(rank_contrast.ranked_contrast(jnp.asarray(logits), *rank_contrast.sorted_ties(keys)))
    d = np.abs(labels - labels.T)
    want = np.zeros(n)
    for i in range(n):
        others = [k for k in range(n) if k != i and valid[k]]
        if not valid[i]:
            continue
        for j in others:
            den = np.log(np.sum(np.exp(logits[i, [k for k in others if d[i, k] >= d[i, j]]].astype(np.float64))))
            want[i] += den - logits[i, j]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert got[5] == 0.0


def test_parallel_path_matches_sequential_path() -> None:
    # CPU runs the sequential passes; accelerators run the parallel ones: both must agree.
    rng = np.random.default_rng(0)
    n = 33
    s = jnp.asarray(rng.normal(size=(n, n)) * 30, jnp.float32)
    # The (position, row) layout: each column is one anchor's sorted keys, with tie runs.
    keys = np.sort(rng.integers(0, 8, size=(n, n)), axis=0)
    keys[:, 3] = 0  # a masked anchor: no real pair in its row
    first = jnp.asarray(np.concatenate([np.ones((1, n), bool), keys[1:] != keys[:-1]], axis=0))
    real = jnp.asarray(keys != 0)
    total_seq, log_w_seq = rank_contrast._contrast_sequential(s, first, real)
    total_par, log_w_par = rank_contrast._contrast_parallel(s, first, real)
    np.testing.assert_allclose(total_seq, total_par, rtol=1e-5)
    np.testing.assert_allclose(log_w_seq, log_w_par, rtol=1e-5)
    np.testing.assert_allclose(
        rank_contrast._share_sequential(s, log_w_seq, real), rank_contrast._share_parallel(s, log_w_par, real), rtol=1e-5, atol=1e-7
    )
    assert float(total_seq[3]) == 0.0


def test_row_argsort_is_a_stable_argsort() -> None:
    rng = np.random.default_rng(0)
    for n in (2, 7, 64, 300):
        # Values differ in the high and the low radix digit, with many ties.
        keys = (rng.integers(0, 6, size=(n, n)).astype(np.uint32) << 28) | rng.integers(0, 3, size=(n, n)).astype(np.uint32)
        np.testing.assert_array_equal(rank_contrast.row_argsort(jnp.asarray(keys)), np.argsort(keys, axis=1, kind="stable"))
    with jax.enable_x64(True):
        keys = rng.integers(0, 2**62, size=(40, 40), dtype=np.uint64) >> rng.integers(0, 62, size=(40, 40)).astype(np.uint64)
        np.testing.assert_array_equal(rank_contrast.row_argsort(jnp.asarray(keys)), np.argsort(keys, axis=1, kind="stable"))
