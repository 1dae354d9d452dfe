"""The baselines (vocal_jax.baselines): constant mean motion by hand, and classical monocular VO
on a rendered drive (its rotations, and the ground truth's scale)."""

from __future__ import annotations


import numpy as np
import pytest

from vocal_jax import baselines, geometry
from vocal_jax.data import kitti
from vocal_jax.synth import dataset
from vocal_jax.synth.paths import car_path


def test_constant_motion_chains_the_mean_exactly():
    mean = np.array([0.05, -0.01, 0.9, 0.002, 0.012, -0.004])
    step = geometry.se3_from_6dof(mean)
    poses = baselines.constant_motion(mean, 7)
    assert poses.shape == (8, 4, 4)
    manual = np.eye(4)
    for k in range(8):
        np.testing.assert_allclose(poses[k], manual, rtol=0, atol=1e-12)
        manual = manual @ step
    np.testing.assert_allclose(geometry.relative_6dof(poses), np.tile(mean, (7, 1)), atol=1e-12)


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> kitti.KittiSequence:
    """The sharpest 25-pair turn of a car-like drive, rendered by synthesize, read back as KITTI."""
    drive = car_path(400, seed=3)
    heading = geometry.relative_6dof(drive)[:, 4]
    moving = geometry.relative_6dof(drive)[:, 2] > 0.3
    window = 25
    score = [np.abs(heading[i : i + window]).sum() if moving[i : i + window].all() else -1 for i in range(len(heading) - window)]
    start = int(np.argmax(score))
    poses = geometry.invert_se3(drive[start]) @ drive[start : start + window + 1]
    assert np.abs(geometry.relative_6dof(poses)[:, 4]).max() > 0.02  # it turns
    root = tmp_path_factory.mktemp("drive")
    # The textured world: corners everywhere, so the test is of the pipeline, not of the texture.
    dataset.synthesize(root, ["00"], frames=None, seed=3, poses=poses, progress=False, worlds="textured")
    return kitti.open_sequence(root, "00")


def _rotation_errors(images: list[np.ndarray], poses: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Angle (deg) between the rotation of the classical baseline's essential-matrix step
    (Shi–Tomasi corners, pyramidal Lucas–Kanade with a forward–backward check, USAC_MAGSAC,
    recoverPose) and the true relative rotation, per consecutive pair."""
    errors = []
    for a, b, rel in zip(images[:-1], images[1:], geometry.relative_motions(poses)):
        est = baselines.pair_motion(a, b, k)
        assert est.ok
        errors.append(np.degrees(geometry.rotation_angle(est.motion[:3, :3].T @ rel[:3, :3])))
    return np.array(errors)


def test_replayed_trajectory_gives_back_its_rotations(drive: kitti.KittiSequence) -> None:
    """A replayed car-like drive, written by synthesize and read back as KITTI: OpenCV's
    essential matrix (USAC_MAGSAC, 0.5 px) on tracked corners recovers each frame's rotation.
    The 25 pairs are the drive's sharpest turn (up to 0.065 rad/frame). Reached: median error
    0.010° (largest 0.15°), against a required well-under-0.1°. Plain RANSAC, which does not
    refine its minimal-sample model, gives 0.040° on the same frames."""
    errors = _rotation_errors([kitti.read_image(p) for p in drive.images], drive.poses, drive.intrinsics)
    assert np.median(errors) < 0.03


def test_classical_vo_turns_the_right_way_at_the_ground_truth_scale(drive: kitti.KittiSequence) -> None:
    frames = [kitti.read_image(p) for p in drive.images[:4]]
    gt = drive.poses[:4]
    poses, info = baselines.classical_vo(iter(frames), drive.intrinsics, gt)
    assert poses.shape == (4, 4, 4) and info == {"pairs": 3, "failed_pairs": 0}
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    est, true = geometry.relative_6dof(poses), geometry.relative_6dof(gt)
    # Each pair's translation length is the ground truth's (monocular VO cannot see scale).
    np.testing.assert_allclose(np.linalg.norm(est[:, :3], axis=1), np.linalg.norm(true[:, :3], axis=1), rtol=1e-9)
    # The heading change (pitch: about camera y) has the true sign and size; the car goes forward.
    assert np.all(np.abs(true[:, 4]) > 0.01) and np.all(np.sign(est[:, 4]) == np.sign(true[:, 4]))
    np.testing.assert_allclose(est[:, 4], true[:, 4], atol=np.radians(0.15))
    assert np.all(est[:, 2] > 0.9 * np.linalg.norm(est[:, :3], axis=1))


def test_the_kept_classical_result_is_read_back_only_for_the_same_frames_and_settings(drive: kitti.KittiSequence, tmp_path, monkeypatch) -> None:
    images = drive.images[:4]
    poses, info = baselines.classical_vo_files([str(p) for p in images], drive.intrinsics, drive.poses[:4])
    key = baselines.classical_key(images, drive.intrinsics, drive.poses[:4])
    path = baselines.save_classical(tmp_path / "04" / baselines.CLASSICAL_FILE, key, poses, info)
    back, back_info = baselines.load_classical(path, key)
    np.testing.assert_array_equal(back, poses)
    assert back_info == info == {"pairs": 3, "failed_pairs": 0}
    # Another key (other frames, ground truth, camera or settings) is not this result.
    assert baselines.classical_key(drive.images[1:5], drive.intrinsics, drive.poses[1:5]) != key
    assert baselines.classical_key(images, drive.intrinsics, drive.poses[:4] * [1, 1, 1, 1.01]) != key
    assert baselines.classical_key(images, drive.intrinsics * 1.01, drive.poses[:4]) != key
    monkeypatch.setattr(baselines, "MAX_CORNERS", baselines.MAX_CORNERS // 2)
    assert baselines.classical_key(images, drive.intrinsics, drive.poses[:4]) != key
    assert baselines.load_classical(path, "0" * 16) is None
    assert baselines.load_classical(tmp_path / "nowhere.npz", key) is None
    path.write_bytes(path.read_bytes()[:50])  # truncated
    assert baselines.load_classical(path, key) is None


def test_a_camera_matrix_cut_from_a_projection_matrix_gives_the_same_motion(drive: kitti.KittiSequence) -> None:
    """``P[:, :3]`` of a KITTI ``calib.txt`` row is a strided view, which OpenCV 5's USAC
    estimators misread (no model on any pair): the baseline must not depend on the layout."""
    projection = np.hstack([drive.intrinsics, np.zeros((3, 1))])
    view = projection[:, :3]
    assert not view.flags["C_CONTIGUOUS"]
    a, b = (kitti.read_image(p) for p in drive.images[:2])
    from_view, from_copy = baselines.pair_motion(a, b, view), baselines.pair_motion(a, b, drive.intrinsics)
    assert from_view.ok and from_copy.ok
    np.testing.assert_array_equal(from_view.motion, from_copy.motion)


def test_pair_motion_without_texture_fails_cleanly() -> None:
    flat = np.full((120, 200), 128, np.uint8)
    est = baselines.pair_motion(flat, flat, np.array([[100.0, 0, 100], [0, 100, 60], [0, 0, 1]]))
    assert not est.ok and est.tracks == 0
    np.testing.assert_array_equal(est.motion, np.eye(4))
