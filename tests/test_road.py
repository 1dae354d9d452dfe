"""Tests of vocal_jax.synth.road: pose checks, the levelled frame, the stations and arc lengths."""

from __future__ import annotations

import numpy as np
import pytest

from vocal_jax import geometry
from vocal_jax.synth import road, scene
from vocal_jax.synth.paths import car_path


def test_check_poses_messages() -> None:
    with pytest.raises(ValueError, match=r"\(n, 4, 4\)"):
        road.check_poses(np.eye(4))
    with pytest.raises(ValueError, match="pose 1 has no rotation"):
        road.check_poses(np.stack([np.eye(4), 2 * np.eye(4)]))
    bad = np.stack([np.eye(4), np.eye(4)])
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="pose 1 has non-finite"):
        scene.build_world(bad, seed=0)


def test_frame_arc_length_is_the_distance_driven_and_stations_interpolate_onto_the_path() -> None:
    poses = car_path(120, seed=3)
    r = road.road(poses)
    centres = r.poses[:, :3, 3]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres[:, [0, 2]], axis=0), axis=1))])
    np.testing.assert_allclose(r.frame_s - road.PATH_EXTENSION, travelled, atol=1e-9)
    at = r.at(r.frame_s)
    # The stations are 1 m apart: interpolated, they pass within centimetres of every camera.
    assert np.abs(at["pos"][:, [0, 2]] - centres[:, [0, 2]]).max() < 0.05
    np.testing.assert_allclose(at["ground"], centres[:, 1] + road.CAMERA_HEIGHT, atol=0.05)
    np.testing.assert_allclose(np.linalg.norm(at["right"], axis=1), 1.0)
    assert np.abs(np.einsum("ij,ij->i", at["right"], at["tangent"])).max() < 1e-9


def test_a_tilted_first_camera_is_levelled() -> None:
    tilt = np.eye(4)
    tilt[:3, :3] = geometry.rotation_from_euler([0.2, 0.0, 0.1])
    r = road.road(tilt @ car_path(40, seed=1))
    np.testing.assert_allclose(r.poses[:, :3, 1].mean(axis=0) / np.linalg.norm(r.poses[:, :3, 1].mean(axis=0)), [0, 1, 0], atol=1e-9)
