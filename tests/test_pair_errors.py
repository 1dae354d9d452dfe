"""Tests for vocal_jax.pair_errors: per-pair errors against figures worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vocal_jax import geometry, pair_errors


def _trajectory(rows: list[list[float]]) -> np.ndarray:
    return geometry.chain(geometry.se3_from_6dof(np.asarray(rows, dtype=np.float64)))


def test_a_scaled_trajectory_has_that_speed_ratio_and_path_ratio() -> None:
    rng = np.random.default_rng(0)
    rel = np.column_stack([rng.normal(0, 0.02, 30), rng.normal(0, 0.01, 30), rng.uniform(0.8, 1.3, 30), np.zeros((30, 3))])
    gt = _trajectory(rel.tolist())
    est = _trajectory((rel * [0.5, 0.5, 0.5, 1, 1, 1]).tolist())  # half the translation, same (no) rotation
    s = pair_errors.pair_summary(pair_errors.pair_errors(gt, est))
    assert s["pairs"] == s["speed_pairs"] == 30
    assert s["speed_ratio"] == pytest.approx(0.5) and s["path_ratio"] == pytest.approx(0.5)
    assert s["forward_error_pct"] == pytest.approx(50.0) and s["forward_error_pct_mean"] == pytest.approx(50.0)
    assert s["rotation_deg"] == pytest.approx(0.0, abs=1e-9) and s["heading_deg"] == pytest.approx(0.0, abs=1e-9)
    same = pair_errors.pair_summary(pair_errors.pair_errors(gt, gt))
    assert same["forward_error_pct"] == 0.0 and same["speed_ratio"] == 1.0 and same["path_ratio"] == pytest.approx(1.0)


def test_rotation_and_heading_errors_by_hand() -> None:
    """Pair 0 turns 0.3° too far in heading (pitch); pair 1 rolls 0.5° that the truth does not;
    pair 2 is right."""
    gt = _trajectory([[0, 0, 1, 0, math.radians(2.0), 0], [0, 0, 1, 0, 0, 0], [0, 0, 1, 0, 0, 0]])
    est = _trajectory([[0, 0, 1, 0, math.radians(2.3), 0], [0, 0, 1, math.radians(0.5), 0, 0], [0, 0, 1, 0, 0, 0]])
    e = pair_errors.pair_errors(gt, est)
    np.testing.assert_allclose(e.heading_deg, [0.3, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(e.rotation_deg, [0.3, 0.5, 0.0], atol=1e-9)
    s = pair_errors.pair_summary(e)
    assert s["heading_deg"] == pytest.approx(0.0, abs=1e-9) and s["heading_deg_mean"] == pytest.approx(0.1)
    assert s["rotation_deg"] == pytest.approx(0.3) and s["rotation_deg_mean"] == pytest.approx(0.8 / 3)


def test_standing_pairs_have_no_speed_error_and_sequences_pool_pair_by_pair() -> None:
    gt = _trajectory([[0, 0, 0.0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0]])
    est = _trajectory([[0, 0, 0.2, 0, 0, 0], [0, 0, 0.9, 0, 0, 0], [0, 0, 1.2, 0, 0, 0]])
    a = pair_errors.pair_errors(gt, est)
    s = pair_errors.pair_summary(a)
    assert (s["pairs"], s["speed_pairs"]) == (3, 2)  # the standing pair has no relative error
    assert s["forward_error_pct"] == pytest.approx(15.0) and s["speed_ratio"] == pytest.approx(1.05)
    assert s["path_ratio"] == pytest.approx(2.3 / 2.0)
    still = pair_errors.pair_summary(pair_errors.pair_errors(gt[:2], est[:2]))
    assert still["speed_pairs"] == 0 and math.isnan(still["forward_error_pct"]) and math.isnan(still["speed_ratio"])
    assert math.isnan(still["path_ratio"])  # no true path to divide by
    b = pair_errors.pair_errors(gt[1:], est[1:])
    pooled = pair_errors.pair_summary([a, b])
    assert pooled["pairs"] == 5 and pooled["speed_pairs"] == 4
    assert pooled["forward_error_pct"] == pytest.approx(pair_errors.pair_summary(pair_errors.PairErrors.concatenate([a, b]))["forward_error_pct"])


def test_pairs_are_binned_by_how_fast_the_car_truly_turns() -> None:
    """Turns of 0.2°, 0.5° (an edge: the upper bin), 1.0°, 2.0° and 3.0° a pair; the estimate
    turns 0.1° too far and drives 10 % too fast in every pair but the 3° one, which it reads 20 % slow."""
    turns = [0.2, 0.5, 1.0, 2.0, 3.0]
    gt = _trajectory([[0, 0, 1.0, 0, math.radians(a), 0] for a in turns])
    est = _trajectory([[0, 0, 1.1 if a < 3 else 0.8, 0, math.radians(a + 0.1), 0] for a in turns])
    e = pair_errors.pair_errors(gt, est)
    np.testing.assert_allclose(e.turn_deg, turns, atol=1e-9)
    bins = pair_errors.by_turn(e)
    assert list(bins) == ["0–0.5°", "0.5–1.5°", "≥1.5°"]
    assert [b["pairs"] for b in bins.values()] == [1, 2, 2]
    assert bins["0–0.5°"]["speed_ratio"] == pytest.approx(1.1) and bins["0.5–1.5°"]["forward_error_pct"] == pytest.approx(10.0)
    assert bins["≥1.5°"]["speed_ratio"] == pytest.approx(0.95) and bins["≥1.5°"]["forward_error_pct"] == pytest.approx(15.0)
    assert all(b["heading_deg"] == pytest.approx(0.1) for b in bins.values())
    # Each bin is pair_summary of its pairs; empty bins are left out; several sequences pool.
    assert bins["≥1.5°"] == pair_errors.pair_summary(e.select(e.turn_deg >= 1.5))
    assert list(pair_errors.by_turn(e, edges=(0.5, 1.5, 10.0))) == ["0–0.5°", "0.5–1.5°", "1.5–10°"]
    assert sum(b["pairs"] for b in pair_errors.by_turn([e, e]).values()) == 10


def test_bad_input_is_refused_in_words() -> None:
    gt = _trajectory([[0, 0, 1.0, 0, 0, 0]] * 3)
    with pytest.raises(ValueError, match="must match frame for frame"):
        pair_errors.pair_errors(gt, gt[:3])
    with pytest.raises(ValueError, match=r"must have shape \(n, 4, 4\) with n ≥ 2"):
        pair_errors.pair_errors(gt[:1], gt[:1])
    bad = gt.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        pair_errors.pair_errors(gt, bad)
