"""The 6-DoF convention (docs/conventions.md §2) against scipy.spatial.transform, round trips, chaining."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vocal_jax import geometry


def _random_6dof(rng, n, *, pitch_range=np.pi / 2):
    v = np.empty((n, 6))
    v[:, :3] = rng.normal(scale=3.0, size=(n, 3))
    v[:, 3] = rng.uniform(-np.pi, np.pi, n)
    v[:, 4] = rng.uniform(-pitch_range, pitch_range, n)
    v[:, 5] = rng.uniform(-np.pi, np.pi, n)
    return v


def _wrapped(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, np.float64), 2.0 * np.pi)


def test_rotation_matches_scipy_extrinsic_xyz():
    rng = np.random.default_rng(0)
    angles = _random_6dof(rng, 200)[:, 3:]
    ours = geometry.rotation_from_euler(angles)
    ref = Rotation.from_euler("xyz", angles).as_matrix()  # extrinsic: Rz · Ry · Rx
    np.testing.assert_allclose(ours, ref, atol=1e-14)
    np.testing.assert_allclose(geometry.euler_from_rotation(ref), Rotation.from_matrix(ref).as_euler("xyz"), atol=1e-12)


def test_single_axis_meaning():
    # roll about camera x, pitch about camera y (the car's heading change), yaw about camera z.
    for axis, idx in (("x", 3), ("y", 4), ("z", 5)):
        v = np.zeros(6)
        v[idx] = 0.3
        np.testing.assert_allclose(geometry.se3_from_6dof(v)[:3, :3], Rotation.from_euler(axis, 0.3).as_matrix(), atol=1e-15)


def test_round_trip_6dof_and_matrix():
    rng = np.random.default_rng(1)
    v = _random_6dof(rng, 2000, pitch_range=np.pi / 2 - 1e-5)
    t = geometry.se3_from_6dof(v)
    back = geometry.sixdof_from_se3(t)
    np.testing.assert_allclose(back[:, :3], v[:, :3], atol=1e-12)
    np.testing.assert_allclose(_wrapped(back[:, 3:] - v[:, 3:]), 0.0, atol=1e-9)
    np.testing.assert_allclose(geometry.se3_from_6dof(back), t, atol=1e-12)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-12, -np.pi / 2 + 1e-12])
def test_gimbal_lock_reproduces_the_matrix(pitch):
    v = np.array([1.0, -2.0, 0.5, 0.7, pitch, -1.1])
    t = geometry.se3_from_6dof(v)
    back = geometry.sixdof_from_se3(t)
    np.testing.assert_allclose(geometry.se3_from_6dof(back), t, atol=1e-9)
    assert abs(back[4] - pitch) < 1e-6


@pytest.mark.parametrize("angle", [np.pi, -np.pi, np.pi - 1e-12, -np.pi + 1e-12])
def test_round_trip_near_pi(angle):
    v = np.array([0.0, 0.0, 1.0, angle, 0.2, angle])
    back = geometry.sixdof_from_se3(geometry.se3_from_6dof(v))
    np.testing.assert_allclose(_wrapped(back[3:] - v[3:]), 0.0, atol=1e-9)


def test_relative_6dof_and_chain_invert_each_other():
    rng = np.random.default_rng(2)
    rel = geometry.se3_from_6dof(_random_6dof(rng, 50) * [1, 1, 1, 0.1, 0.1, 0.1])
    poses = geometry.chain(rel)
    assert poses.shape == (51, 4, 4)
    np.testing.assert_array_equal(poses[0], np.eye(4))
    labels = geometry.relative_6dof(poses)
    np.testing.assert_allclose(geometry.se3_from_6dof(labels), rel, atol=1e-9)
    np.testing.assert_allclose(geometry.chain(geometry.se3_from_6dof(labels)), poses, atol=1e-9)


def test_relative_is_in_the_earlier_cameras_frame():
    # Camera 1 is camera 0 turned 90° about y, then camera 2 is 1 m further along camera 1's z.
    t1 = geometry.se3_from_6dof(np.array([0, 0, 0, 0, np.pi / 2, 0.0]))
    t2 = t1 @ geometry.se3_from_6dof(np.array([0, 0, 1.0, 0, 0, 0]))
    labels = geometry.relative_6dof(np.stack([np.eye(4), t1, t2]))
    np.testing.assert_allclose(labels[1], [0, 0, 1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(t2[:3, 3], [1, 0, 0], atol=1e-12)  # world x, as y points down


def test_invert_and_rotation_angle():
    rng = np.random.default_rng(3)
    t = geometry.se3_from_6dof(_random_6dof(rng, 20))
    np.testing.assert_allclose(geometry.invert_se3(t) @ t, np.broadcast_to(np.eye(4), t.shape), atol=1e-12)
    rots = Rotation.random(100, random_state=4)
    np.testing.assert_allclose(geometry.rotation_angle(rots.as_matrix()), rots.magnitude(), atol=1e-12)
    assert geometry.rotation_angle(Rotation.from_rotvec([1e-9, 0, 0]).as_matrix()) == pytest.approx(1e-9, rel=1e-6)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        geometry.se3_from_6dof(np.zeros(5))
    with pytest.raises(ValueError, match=r"\(n, 4, 4\)"):
        geometry.relative_6dof(np.zeros((3, 3, 3)))


def test_change_frame_commutes_with_chaining_and_inverts():
    """Motions of one camera in another's axes on the same rig: chaining them gives the poses in
    those axes, and the inverse rotation brings them back."""
    rng = np.random.default_rng(4)
    steps = geometry.se3_from_6dof(np.column_stack([rng.normal(0, 0.1, (7, 2)), rng.uniform(0.5, 1.5, 7), rng.normal(0, 0.02, (7, 3))]))
    r = geometry.rotation_from_euler(np.array([0.03, -0.01, 0.02]))
    moved = geometry.change_frame(steps, r)
    np.testing.assert_allclose(geometry.chain(moved), geometry.change_frame(geometry.chain(steps), r), atol=1e-12)
    np.testing.assert_allclose(geometry.change_frame(moved, r.T), steps, atol=1e-12)
    np.testing.assert_allclose(geometry.rotation_angle(moved[:, :3, :3]), geometry.rotation_angle(steps[:, :3, :3]), atol=1e-12)  # a turn is a turn
    np.testing.assert_allclose(np.linalg.norm(moved[:, :3, 3], axis=1), np.linalg.norm(steps[:, :3, 3], axis=1), atol=1e-12)


def test_mirror_changes_the_labels_as_the_matrices_say():
    """mirror_6dof(v) is the six numbers of M·T(v)·M, M = diag(−1, 1, 1, 1), for any motion."""
    rng = np.random.default_rng(7)
    v = np.concatenate([rng.normal(size=(200, 3)), rng.uniform(-1.2, 1.2, size=(200, 3))], axis=1)
    mirrored = geometry.sixdof_from_se3(geometry.MIRROR @ geometry.se3_from_6dof(v) @ geometry.MIRROR)
    np.testing.assert_allclose(mirrored, geometry.mirror_6dof(v), atol=1e-12)
    # A whole trajectory: mirroring every pose mirrors every label, and chaining commutes with it.
    poses = geometry.chain(geometry.se3_from_6dof(v[:20] * 0.1))
    np.testing.assert_allclose(geometry.relative_6dof(geometry.MIRROR @ poses @ geometry.MIRROR), geometry.mirror_6dof(geometry.relative_6dof(poses)), atol=1e-12)


def test_rigid_flow_of_a_plane_approached_and_of_the_sky():
    """A fronto-parallel plane at 10 m, the camera 2 m closer: each pixel moves away from the
    principal point by 10 / 8; its depth becomes 8 m. At infinity a translation moves nothing."""
    k = np.array([[50.0, 0, 10.0], [0, 60.0, 7.0], [0, 0, 1]])
    forward = geometry.se3_from_6dof(np.array([0, 0, 2.0, 0, 0, 0]))
    flow, next_depth = geometry.rigid_flow(np.full((15, 21), 10.0), forward, k)
    u, v = np.meshgrid(np.arange(21.0), np.arange(15.0))
    np.testing.assert_allclose(flow[..., 0], (u - 10.0) * (10.0 / 8.0 - 1.0), atol=1e-9)
    np.testing.assert_allclose(flow[..., 1], (v - 7.0) * (10.0 / 8.0 - 1.0), atol=1e-9)
    np.testing.assert_allclose(next_depth, 8.0)
    sky, sky_depth = geometry.rigid_flow(np.full((15, 21), np.inf), forward, k)
    np.testing.assert_allclose(sky, 0.0, atol=1e-12)
    assert np.isinf(sky_depth).all()
