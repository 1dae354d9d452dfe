"""Tests for vocal_jax.metrics: KITTI drift against hand-derived figures, ATE/RPE."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vocal_jax import geometry, metrics
from vocal_jax.data import kitti

# The devkit's segment lengths (evaluate_odometry.cpp: lengths[] = {100, …, 800}), written out
# here rather than read from vocal_jax.metrics, so the expectations do not follow a change there.
LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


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
    assert json.dumps(json.loads(json.dumps(d))) == json.dumps(d)  # text, as empty speed bins hold NaN (≠ NaN)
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
        metrics.read_pose_pair(gt_path, est_path)
    assert str(gt_path) in str(info.value) and str(est_path) in str(info.value)
    assert "20" in str(info.value) and "19" in str(info.value)


def test_pose_pair_reads_13_column_ground_truth(tmp_path: Path) -> None:
    gt = straight(301)
    est = gt.copy()
    est[:, :3, 3] *= 0.95
    lines = [" ".join([f"{0.1 * i:.6f}"] + [f"{v:.9e}" for v in p[:3].reshape(-1)]) for i, p in enumerate(gt)]
    (tmp_path / "gt13.txt").write_text("\n".join(lines) + "\n")
    kitti.write_poses(tmp_path / "est.txt", est)
    gt_read, est_read = metrics.read_pose_pair(tmp_path / "gt13.txt", tmp_path / "est.txt")
    assert metrics.kitti_drift(gt_read, est_read) == metrics.kitti_drift(gt, est)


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


# --- Speed (the devkit's saveErrorPlots speed bins) ---------------------------------------------


def devkit_scan(dist: list[float], lengths=LENGTHS, step: int = 10) -> list[tuple[int, int, float]]:
    """(first, last, length) of every segment, by the devkit's linear scan, in its order."""
    out = []
    for first in range(0, len(dist), step):
        for length in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last != -1:
                out.append((first, last, length))
    return out


def path_from_steps(steps: list[float]) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(steps) + 1, 1, 1))
    poses[1:, 2, 3] = np.cumsum(steps)
    return poses


def test_speed_of_a_constant_speed_path_by_hand() -> None:
    # 12.5 m/s at 10 frames/s: 1.25 m a frame (exact in float32). A segment of L metres ends
    # L / 1.25 + 1 frames on (the first frame strictly past L), so it counts L / 1.25 + 2 frames
    # and the devkit's speed is L / (0.1 · (L / 1.25 + 2)): 12.195 m/s at 100 m … 12.461 at 800 m.
    n = 1001
    gt = straight(n, spacing=1.25)
    est = gt.copy()
    est[:, :3, 3] *= 1.05
    for devkit_float32 in (True, False):
        seg = metrics.segment_errors(gt, est, devkit_float32=devkit_float32)
        expected = [length / (0.1 * (length / 1.25 + 2)) for first in range(0, n, 10) for length in LENGTHS
                    if first + int(length / 1.25) + 1 <= n - 1]
        assert len(seg) == len(expected)
        assert np.all(seg.last_frame - seg.first_frame == seg.length / 1.25 + 1)
        if devkit_float32:
            assert seg.speed.tolist() == [float(np.float32(v)) for v in expected]
        else:
            np.testing.assert_allclose(seg.speed, expected, rtol=1e-15)
    d = metrics.drift_summary(seg)
    # 12.195 … 12.461 m/s: inside |s − 12| < 2 and |s − 14| < 2, outside |s − 10| < 2 (2.195).
    assert [k for k, v in d["per_speed"].items() if v["segments"]] == ["12", "14"]
    for key in ("12", "14"):
        assert d["per_speed"][key] == {"t_rel": d["t_rel"], "r_rel": d["r_rel"], "segments": d["segments"]}
    assert list(d["per_speed"]) == [f"{v}" for v in range(2, 25, 2)]
    assert all(math.isnan(v["t_rel"]) and math.isnan(v["r_rel"]) for k, v in d["per_speed"].items() if k not in ("12", "14"))


def test_speed_bins_are_open_overlapping_intervals() -> None:
    # 1.02 m a frame: a 100 m segment ends 99 frames on (98 · 1.02 = 99.96 ≤ 100 < 100.98), so it
    # counts 100 frames and its speed is 100 / (0.1 · 100) = 10 m/s exactly, also in float32:
    # |10 − 8| = |10 − 12| = 2 is not < 2, so it is in bin 10 only. 200 m: 197 frames on, 198
    # frames, 10.10 m/s (bins 10 and 12); 300 m: 10.14 m/s, …
    gt = straight(1001, spacing=1.02)
    seg = metrics.segment_errors(gt, gt)
    by_length = {length: set(seg.speed[seg.length == length].tolist()) for length in LENGTHS}
    assert by_length[100.0] == {10.0}
    assert by_length[200.0] == {float(np.float32(200 / (0.1 * 198)))}
    per = metrics.drift_summary(seg)["per_speed"]
    assert per["8"]["segments"] == 0
    assert per["10"]["segments"] == len(seg)
    assert per["12"]["segments"] == len(seg) - int(np.sum(seg.length == 100.0)) > 0
    assert all(per[k]["segments"] == 0 for k in per if k not in ("10", "12"))


def test_two_speed_path_splits_into_bins_as_the_devkit() -> None:
    # 500 frames at 0.5 m a frame (5 m/s), then 700 at 2 m a frame (20 m/s), with an estimate
    # that is 3 % long on the slow half and 8 % long on the fast one. Segments inside one half
    # sit at ~5 or ~20 m/s, those across the change in between; each is checked by hand here.
    steps = [0.5] * 500 + [2.0] * 700
    gt = path_from_steps(steps)
    est = path_from_steps([s * (1.03 if s < 1 else 1.08) for s in steps])
    dist = [0.0]
    for s in steps:
        dist.append(dist[-1] + s)  # exact: 0.5 and 2 sum exactly in float32 and float64
    scan = devkit_scan(dist)
    hand_speed = [length / (0.1 * (last - first + 1)) for first, last, length in scan]
    hand_terr = [abs((est[last, 2, 3] - est[first, 2, 3]) - (dist[last] - dist[first])) / length for first, last, length in scan]
    for devkit_float32 in (True, False):
        seg = metrics.segment_errors(gt, est, devkit_float32=devkit_float32)
        assert list(zip(seg.first_frame.tolist(), seg.last_frame.tolist(), seg.length.tolist())) == scan
        np.testing.assert_allclose(seg.speed, hand_speed, rtol=1e-7 if devkit_float32 else 1e-15)
        per = metrics.drift_summary(seg)["per_speed"]
        for centre in range(2, 25, 2):
            members = [i for i, v in enumerate(hand_speed) if abs(v - centre) < 2.0]
            assert per[f"{centre}"]["segments"] == len(members), centre
            if members:
                assert per[f"{centre}"]["t_rel"] == pytest.approx(100.0 * np.mean([hand_terr[i] for i in members]), rel=1e-5)
            else:
                assert math.isnan(per[f"{centre}"]["t_rel"])
    speeds = np.array(hand_speed)
    assert speeds.min() < 5.0 and speeds.max() > 19.0 and np.any((speeds > 8) & (speeds < 16))  # both halves and the change
    # A segment counts in one or two bins; none beyond 26 m/s, so per-bin counts add up to at most 2×.
    total = sum(v["segments"] for v in per.values())
    assert len(seg) < total <= 2 * len(seg)


def test_speed_bin_with_fewer_than_three_segments_is_kept() -> None:
    # 105 frames at 1.02 m a frame: only start frame 0 reaches 100 m (start 10 would need frame 109).
    seg = metrics.segment_errors(straight(105, spacing=1.02), straight(105, spacing=1.02 * 1.1))
    d = metrics.drift_summary(seg)
    assert len(seg) == 1 and seg.speed.tolist() == [10.0]
    assert d["per_speed"]["10"] == {"t_rel": d["t_rel"], "r_rel": 0.0, "segments": 1}  # the devkit would not write it
    assert metrics.DEVKIT_MIN_SEGMENTS == 3
    assert metrics.drift_summary([])["per_speed"]["10"]["segments"] == 0


def test_per_length_unchanged_by_per_speed() -> None:
    rng = np.random.default_rng(5)
    gt = curved(1200)
    est = geometry.chain(geometry.relative_motions(gt) @ geometry.se3_from_6dof(rng.normal(scale=[0.02, 0.01, 0.03, 1e-3, 2e-3, 1e-3], size=(1199, 6))))
    seg = metrics.segment_errors(gt, est)
    d = metrics.drift_summary(seg)
    assert list(d) == ["t_rel", "r_rel", "segments", "per_length", "per_speed"]
    assert list(d["per_length"]) == [f"{length:g}" for length in LENGTHS]
    for length in LENGTHS:
        mask = seg.length == length
        assert d["per_length"][f"{length:g}"] == {
            "t_rel": float(100.0 * seg.t_err[mask].mean()),
            "r_rel": float(100.0 * np.degrees(seg.r_err[mask].mean())),
            "segments": int(mask.sum()),
        }
    without = metrics.drift_summary(seg, speeds=())
    assert without.pop("per_speed") == {} and without == {k: v for k, v in d.items() if k != "per_speed"}


def test_devkit_lengths_include_800_m_segments() -> None:
    assert metrics.DEVKIT_LENGTHS == (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
    # 1 m a frame over 1000 m: a segment of L from start f (every 10th frame) ends at frame
    # f + L + 1, which exists for f ≤ 999 − L: ⌊(999 − L) / 10⌋ + 1 starts; 800 m: 20 of them.
    n = 1001
    gt = straight(n)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    d = metrics.kitti_drift(gt, est)
    expected = {100: 90, 200: 80, 300: 70, 400: 60, 500: 50, 600: 40, 700: 30, 800: 20}
    assert {float(k): v["segments"] for k, v in d["per_length"].items()} == {float(k): v for k, v in expected.items()}
    assert d["segments"] == sum(expected.values()) == 440
    # Each segment spans L + 1 m, so its error is 0.02 (L + 1) m: the 800 m bin is 2.0025 %.
    assert d["per_length"]["800"]["t_rel"] == pytest.approx(2.0 * 801 / 800, rel=1e-6)


def test_with_truth_puts_a_heading_error_in_the_heading():
    """A trajectory whose only error is a heading bias: with the true heading its drift is gone,
    with the true forward motion it is not, and with every DoF true it is the ground truth."""
    rel = np.zeros((600, 6))
    rel[:, 2] = 1.0 + 0.2 * np.sin(np.arange(600) / 40.0)
    rel[:, 4] = 0.01 * np.sin(np.arange(600) / 25.0)
    est = rel.copy()
    est[:, 4] += 0.002  # 0.11 degrees a frame
    gt, est_poses = (geometry.chain(geometry.se3_from_6dof(v)) for v in (rel, est))
    drift = {name: metrics.kitti_drift(gt, metrics.with_truth(gt, est_poses, dofs)) for name, dofs in metrics.DRIFT_SOURCES.items()}
    assert metrics.kitti_drift(gt, est_poses)["t_rel"] > 5.0
    assert drift["true heading"]["t_rel"] < 0.01 and drift["true heading"]["r_rel"] < 1e-6
    assert drift["true forward"]["t_rel"] == pytest.approx(metrics.kitti_drift(gt, est_poses)["t_rel"], rel=0.2)
    np.testing.assert_allclose(metrics.with_truth(gt, est_poses, ("x", "y", "z", "roll", "pitch", "yaw")), gt, atol=1e-9)
    with pytest.raises(ValueError, match=r"\['heading'\] are not DoF names"):
        metrics.with_truth(gt, est_poses, ("heading",))
    with pytest.raises(ValueError, match="must match frame for frame"):
        metrics.with_truth(gt, est_poses[:-1], ("z",))
