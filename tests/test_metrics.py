"""Tests for vocal_jax.metrics: KITTI drift against hand-derived figures, ATE/RPE, rankings vs scipy."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from vocal_jax import geometry, metrics
from vocal_jax.data import kitti

LENGTHS = metrics.DEVKIT_LENGTHS


def straight(n: int, spacing: float = 1.0) -> np.ndarray:
    """(n, 4, 4) poses driving along camera z, ``spacing`` metres a frame."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = spacing * np.arange(n)
    return poses


def starts_reaching(n: int, length: float, *, step: int = 10) -> list[int]:
    """Start frames of a 1 m/frame path of n frames whose segment of ``length`` ends inside it.

    The devkit ends a segment at the first frame strictly past start + length: frame
    start + length + 1 here, which must exist (index ≤ n − 1).
    """
    return [f for f in range(0, n, step) if f + int(length) + 1 <= n - 1]


@pytest.mark.parametrize("devkit_float32", [True, False])
def test_pure_scale_error(devkit_float32: bool) -> None:
    n = 1001
    gt = straight(n)
    est = gt.copy()
    est[:, :3, 3] *= 1.1
    # Each segment spans L + 1 m, so its error is 0.1 (L + 1) m over the nominal L.
    t_errs = [0.1 * (length + 1) / length for length in LENGTHS for _ in starts_reaching(n, length)]
    d = metrics.kitti_drift(gt, est, devkit_float32=devkit_float32)
    tol = 1e-6 if devkit_float32 else 1e-12
    assert d["segments"] == len(t_errs)
    assert d["t_rel"] == pytest.approx(100.0 * np.mean(t_errs), rel=tol)
    assert d["r_rel"] == 0.0
    for length in LENGTHS:
        per = d["per_length"][f"{length:g}"]
        assert per["segments"] == len(starts_reaching(n, length))
        assert per["t_rel"] == pytest.approx(10.0 * (length + 1) / length, rel=tol)


@pytest.mark.parametrize("devkit_float32", [True, False])
def test_constant_yaw_rate_error(devkit_float32: bool) -> None:
    """Straight GT; the estimate turns by ω about camera y every frame while moving 1 m."""
    n, omega = 901, 1e-3
    gt = straight(n)
    rel = np.tile(np.eye(4), (n - 1, 1, 1))
    rel[:, :3, :3] = Rotation.from_rotvec([0.0, omega, 0.0]).as_matrix()
    rel[:, 2, 3] = 1.0
    est = geometry.chain(rel)
    t_errs, r_errs = [], []
    for length in LENGTHS:
        for _ in starts_reaching(n, length):
            k = int(length) + 1  # frames in the segment
            # Estimated displacement: Σ_j Ry(jω)·e_z = (Σ sin jω, 0, Σ cos jω); GT's is (0, 0, k).
            # E = inv(ΔP)·ΔG rotates by −kω; its translation has the norm of their difference.
            sx = sum(math.sin(j * omega) for j in range(k))
            sz = sum(math.cos(j * omega) for j in range(k))
            t_errs.append(math.hypot(sx, k - sz) / length)
            r_errs.append(k * omega / length)
    d = metrics.kitti_drift(gt, est, devkit_float32=devkit_float32)
    assert d["segments"] == len(t_errs)
    # float32 acos resolves a 0.1 rad angle to ~1e-6; float64 is exact to rounding.
    tol = 1e-4 if devkit_float32 else 1e-9
    assert d["t_rel"] == pytest.approx(100.0 * np.mean(t_errs), rel=tol)
    assert d["r_rel"] == pytest.approx(100.0 * math.degrees(np.mean(r_errs)), rel=tol)


@pytest.mark.parametrize("n", [2, 50, 101])
def test_path_shorter_than_100m_has_no_segment(n: int) -> None:
    # 101 frames reach exactly 100 m, which the devkit does not count as exceeding 100 m.
    gt = straight(n)
    d = metrics.kitti_drift(gt, gt)
    assert d["segments"] == 0 and math.isnan(d["t_rel"]) and math.isnan(d["r_rel"])
    assert all(v["segments"] == 0 and math.isnan(v["t_rel"]) for v in d["per_length"].values())
    json.dumps(d)  # NaN is allowed by json; the structure must be plain Python


def test_end_frame_follows_the_devkit_scan() -> None:
    rng = np.random.default_rng(3)
    spacing = rng.uniform(0.2, 3.0, size=399)
    gt = np.tile(np.eye(4), (400, 1, 1))
    gt[1:, 2, 3] = np.cumsum(spacing)
    seg = metrics.segment_errors(gt, gt, step=7, lengths=(50.0, 120.0), devkit_float32=False)
    dist = [0.0]
    for s in spacing:
        dist.append(dist[-1] + s)
    expected = []
    for first in range(0, 400, 7):
        for length in (50.0, 120.0):
            last = next((i for i in range(first, 400) if dist[i] > dist[first] + length), -1)
            if last != -1:
                expected.append((first, last, length))
    assert list(zip(seg.first_frame.tolist(), seg.last_frame.tolist(), seg.length.tolist())) == expected
    assert np.all(seg.t_err == 0) and np.all(seg.r_err == 0)


def test_float32_distances_like_the_devkit() -> None:
    # A first step of 100 + 1e-6 m is 100.0 in float32: the devkit does not see it exceed 100 m.
    gt = straight(30)
    gt[1:, 2, 3] += 1e-6 + 99.0
    assert metrics.segment_errors(gt, gt, lengths=(100.0,), devkit_float32=False).last_frame.tolist() == [1]
    assert metrics.segment_errors(gt, gt, lengths=(100.0,), devkit_float32=True).last_frame.tolist() == [2]


def test_overall_figure_is_a_flat_mean_over_all_segments() -> None:
    gt_a, gt_b = straight(400), straight(1001)
    est_a = gt_a.copy()
    est_a[:, :3, 3] *= 1.1
    seg_a, seg_b = metrics.segment_errors(gt_a, est_a), metrics.segment_errors(gt_b, gt_b)
    total = metrics.drift_summary([seg_a, seg_b])
    errs = [0.1 * (length + 1) / length for length in LENGTHS for _ in starts_reaching(400, length)]
    n_b = sum(len(starts_reaching(1001, length)) for length in LENGTHS)
    assert total["segments"] == len(errs) + n_b
    # A per-sequence average would give (mean(errs) + 0) / 2 instead.
    assert total["t_rel"] == pytest.approx(100.0 * sum(errs) / (len(errs) + n_b), rel=1e-6)
    assert metrics.drift_summary(seg_a)["t_rel"] == pytest.approx(100.0 * np.mean(errs), rel=1e-6)
    assert metrics.drift_summary([])["segments"] == 0


def test_result_is_plain_json() -> None:
    gt = straight(1001)
    d = metrics.kitti_drift(gt, gt)
    assert json.loads(json.dumps(d)) == d
    assert sorted(d["per_length"]) == sorted(f"{length:g}" for length in LENGTHS)
    assert all(type(v) in (int, float) for per in d["per_length"].values() for v in per.values())


def test_bad_input_messages(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="ground truth has 20 poses but the estimate has 19"):
        metrics.kitti_drift(straight(20), straight(19))
    with pytest.raises(ValueError, match=r"est_poses must have shape \(n, 4, 4\)"):
        metrics.kitti_drift(straight(20), np.zeros((20, 3, 4)))
    with pytest.raises(ValueError, match="lengths must be positive"):
        metrics.kitti_drift(straight(20), straight(20), lengths=(0.0,))
    gt_path, est_path = tmp_path / "gt" / "04.txt", tmp_path / "est" / "04.txt"
    kitti.write_poses(gt_path, straight(20))
    kitti.write_poses(est_path, straight(19))
    with pytest.raises(ValueError) as info:
        metrics.evaluate_pose_files(gt_path, est_path)
    assert str(gt_path) in str(info.value) and str(est_path) in str(info.value)
    assert "20" in str(info.value) and "19" in str(info.value)


def test_evaluate_pose_files_reads_13_column_ground_truth(tmp_path: Path) -> None:
    gt = straight(301)
    est = gt.copy()
    est[:, :3, 3] *= 0.95
    lines = [" ".join([f"{0.1 * i:.6f}"] + [f"{v:.9e}" for v in p[:3].reshape(-1)]) for i, p in enumerate(gt)]
    (tmp_path / "gt13.txt").write_text("\n".join(lines) + "\n")
    kitti.write_poses(tmp_path / "est.txt", est)
    assert metrics.evaluate_pose_files(tmp_path / "gt13.txt", tmp_path / "est.txt") == metrics.kitti_drift(gt, est)


def curved(n: int) -> np.ndarray:
    rel = np.zeros((n - 1, 6))
    rel[:, 2] = 1.0
    rel[:, 4] = 0.02 * np.sin(np.arange(n - 1) / 7.0)
    rel[:, 3] = 0.01 * np.cos(np.arange(n - 1) / 5.0)
    return geometry.chain(geometry.se3_from_6dof(rel))


def test_ate_se3_and_sim3() -> None:
    gt = curved(120)
    rigid = geometry.se3_from_6dof(np.array([3.0, -1.0, 2.0, 0.3, -0.2, 0.5]))
    moved = rigid @ gt
    ate = metrics.absolute_trajectory_error(gt, moved)
    assert ate["se3"] < 1e-9 and ate["sim3"] < 1e-9
    scaled = moved.copy()
    scaled[:, :3, 3] *= 2.0
    ate = metrics.absolute_trajectory_error(gt, scaled)
    assert ate["sim3"] < 1e-9 and ate["sim3_scale"] == pytest.approx(0.5)
    assert ate["se3"] > 1.0  # a scale error is not forgiven by the default figure
    with pytest.raises(ValueError, match="span a plane"):
        metrics.absolute_trajectory_error(straight(10), straight(10))


def test_rpe_per_frame() -> None:
    gt = curved(60)
    rel = geometry.relative_motions(gt)
    extra = geometry.se3_from_6dof(np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
    rpe = metrics.relative_pose_error(gt, geometry.chain(rel @ extra))
    # Each relative motion is off by exactly 0.1 m and no rotation: E = inv(Q_rel)·P_rel = extra.
    assert rpe["trans_m"]["mean"] == pytest.approx(0.1) and rpe["trans_m"]["rmse"] == pytest.approx(0.1)
    assert rpe["rot_deg"]["mean"] == pytest.approx(0.0, abs=1e-6)
    turn = geometry.se3_from_6dof(np.array([0.0, 0.0, 0.0, 0.0, 0.01, 0.0]))
    rpe = metrics.relative_pose_error(gt, geometry.chain(rel @ turn))
    assert rpe["rot_deg"]["mean"] == pytest.approx(math.degrees(0.01), rel=1e-6)


def features_for(values: np.ndarray, rng: np.random.Generator, d: int = 16) -> np.ndarray:
    """Features whose dominant direction carries a monotone function of the values, plus noise."""
    axis = rng.normal(size=d)
    axis /= np.linalg.norm(axis)
    return 5.0 + np.outer(np.tanh(values), 4.0 * axis) + 0.3 * rng.normal(size=(values.size, d))


def test_principal_direction_matches_an_independent_pca() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=300)
    f = features_for(y, rng)
    mean, direction = metrics.fit_principal_direction(f, y)
    eigval, eigvec = np.linalg.eigh(np.cov(f, rowvar=False))
    top = eigvec[:, np.argmax(eigval)]
    np.testing.assert_allclose(mean, f.mean(axis=0))
    assert abs(abs(float(top @ direction)) - 1.0) < 1e-9
    assert stats.spearmanr((f - mean) @ direction, y).statistic > 0
    # Negated labels flip the sign, so the training correlation stays positive.
    _, flipped = metrics.fit_principal_direction(f, -y)
    np.testing.assert_allclose(flipped, -direction)


def test_rank_correlations_against_scipy() -> None:
    rng = np.random.default_rng(1)
    y_train, y_test = rng.normal(size=200), rng.normal(size=80)
    f_train = features_for(y_train, rng)
    mean, direction = metrics.fit_principal_direction(f_train, y_train)
    f_test = f_train[:80] + 0.5 * rng.normal(size=(80, f_train.shape[1]))
    got = metrics.rank_correlations(f_test, y_test, mean, direction)
    proj = (f_test - mean) @ direction
    assert got["spearman"] == pytest.approx(stats.spearmanr(proj, y_test).statistic, abs=1e-12)
    assert got["kendall"] == pytest.approx(stats.kendalltau(proj, y_test).statistic, abs=1e-12)
    good = metrics.rank_correlations(f_train, y_train, mean, direction)
    assert good["spearman"] > 0.9 and good["kendall"] > 0.7


def test_rank_correlations_undefined_cases_are_nan() -> None:
    rng = np.random.default_rng(2)
    f = rng.normal(size=(30, 4))
    mean, direction = metrics.fit_principal_direction(f, rng.normal(size=30))
    for values in (np.full(30, 0.25), np.arange(30.0)):
        feats = f if values[0] == 0.25 else np.tile(f[:1], (30, 1))  # constant labels, then constant features
        got = metrics.rank_correlations(feats, values, mean, direction)
        assert math.isnan(got["spearman"]) and math.isnan(got["kendall"])
    got = metrics.rank_correlations(f[:1], np.ones(1), mean, direction)
    assert math.isnan(got["spearman"])
    # Constant training labels: no correlation to sign by; the direction is still a unit PC.
    _, direction = metrics.fit_principal_direction(f, np.zeros(30))
    assert np.linalg.norm(direction) == pytest.approx(1.0) and direction[np.argmax(np.abs(direction))] > 0
    with pytest.raises(ValueError, match=r"features must be \(n, d\) and values \(n,\)"):
        metrics.rank_correlations(f, np.zeros(29), mean, direction)
