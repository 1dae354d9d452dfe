"""Tests of vocal_jax.synth.paths: the car-like trajectories and their label statistics."""

from __future__ import annotations

import numpy as np
import pytest

from vocal_jax import geometry
from vocal_jax.synth import paths

SEEDS = (0, 1, 2)
FRAMES = 3000  # 5 minutes of driving: several decks of manoeuvres


@pytest.fixture(scope="module")
def labels() -> dict[int, np.ndarray]:
    return {seed: geometry.relative_6dof(paths.car_path(FRAMES, seed=seed)) for seed in SEEDS}


def test_shape_start_and_rigidity() -> None:
    poses = paths.car_path(200, seed=4)
    assert poses.shape == (200, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    rot = poses[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (200, 4)))


def test_deterministic_per_seed() -> None:
    np.testing.assert_array_equal(paths.car_path(300, seed=9), paths.car_path(300, seed=9))
    assert not np.allclose(paths.car_path(300, seed=9), paths.car_path(300, seed=10))
    # A longer path starts like a shorter one with the same seed.
    np.testing.assert_array_equal(paths.car_path(300, seed=9), paths.car_path(400, seed=9)[:300])


def test_single_frame_and_bad_length() -> None:
    np.testing.assert_array_equal(paths.car_path(1, seed=0), np.eye(4)[None])
    with pytest.raises(ValueError, match="n_frames"):
        paths.car_path(0, seed=0)


@pytest.mark.parametrize("seed", SEEDS)
def test_labels_look_like_driving(labels: dict[int, np.ndarray], seed: int) -> None:
    x, y, z, roll, pitch, yaw = labels[seed].T
    # Forward motion: never backwards, at most 15 m/s at 10 Hz, a broad range of speeds.
    assert z.min() >= -1e-9 and z.max() <= paths.MAX_SPEED / paths.FRAME_HZ + 1e-9
    assert np.percentile(z, 90) > 1.0 and np.median(z) > 0.3
    # Stops: runs of frames standing still.
    assert (z < 1e-3).sum() >= 10
    # Heading changes of both signs, as large as city turns, small on average.
    assert pitch.min() < -0.03 and pitch.max() > 0.03
    assert np.abs(pitch).max() < 0.12 and np.median(np.abs(pitch)) < 0.01
    # Sideways and vertical motion of a few centimetres; roll/yaw jitter of about 1e-3 rad.
    assert np.abs(x).max() < 0.1 and np.abs(y).max() < 0.1
    assert 2e-4 < np.std(roll) < 5e-3 and 2e-4 < np.std(yaw) < 5e-3
    assert np.abs(roll).max() < 0.02 and np.abs(yaw).max() < 0.02


def test_turns_accumulate_to_intersections(labels: dict[int, np.ndarray]) -> None:
    """Over a long drive the heading wanders through turns of both directions, beyond ±60°."""
    for lab in labels.values():
        heading = np.cumsum(lab[:, 4])
        window = 150  # 15 s
        change = heading[window:] - heading[:-window]
        assert change.max() > np.pi / 3 and change.min() < -np.pi / 3


def test_kitti_drives_follow_kittis_speeds_and_turn_rates() -> None:
    """Drives of the ``kitti`` prior against the statistics of KITTI's training sequences that
    paths.py records. Seen (16 drives × 600 frames): median speed 9.26 m/s (KITTI 9.67),
    |yaw rate| 90 % quantile 0.257 rad/s (0.27), 3 % of the frames standing (the random
    drives, with their ramps: 7.81 m/s, 0.328 rad/s, 6.4 %)."""
    speed, yaw = [], []
    for seed in range(16):
        rel = geometry.relative_6dof(paths.car_path(600, seed=seed, prior=paths.DRIVES["kitti"]))
        speed.append(np.linalg.norm(rel[:, :3], axis=1) * paths.FRAME_HZ)
        yaw.append(np.abs(rel[:, 4]) * paths.FRAME_HZ)
    speed, yaw = np.concatenate(speed), np.concatenate(yaw)
    kitti_median = np.interp(0.5, paths.KITTI_QUANTILES, paths.KITTI_SPEED)
    assert abs(np.median(speed) - kitti_median) < 0.1 * kitti_median
    assert abs(np.quantile(yaw, 0.9) - 0.27) < 0.15 * 0.27
    assert (speed < 0.3).mean() < 0.05
    random = np.concatenate([np.linalg.norm(geometry.relative_6dof(paths.car_path(600, seed=s))[:, :3], axis=1) for s in range(16)]) * paths.FRAME_HZ
    assert np.median(random) < 0.9 * kitti_median  # the prior is what moves the speeds


def test_random_drives_take_ramps_fast_within_the_lateral_limit(labels: dict[int, np.ndarray]) -> None:
    """Ramps: some pairs turn more than 2 deg a frame above 0.8 m/frame (KITTI's on-ramp in 01:
    2.3 deg at 1.0 m/frame), and no turn exceeds MAX_LATERAL_ACCEL (v²κ = v·ω) by more than the
    steering lag allows: the limit caps the target curvature, and a car that speeds up out of a
    ramp before its wheel has come back overshoots it (by up to 12 % over these seeds)."""
    for lab in labels.values():
        z, turn = lab[:, 2], np.abs(lab[:, 4])
        assert ((z > 0.8) & (turn > np.radians(2.0))).sum() >= 10
        lateral = (z * paths.FRAME_HZ) * (turn * paths.FRAME_HZ)
        assert lateral.max() <= paths.MAX_LATERAL_ACCEL * 1.15
