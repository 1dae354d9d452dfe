"""Tests of vocal_jax.synth.traffic: cars that move on their own, measured on rendered frames.

The claim to check is the one that matters for odometry: where a moving car is, the image
moves as the car's own motion and the camera's say, not as the camera's motion alone.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from vocal_jax import geometry
from vocal_jax.synth import dataset, traffic
from vocal_jax.synth.camera import CameraEffects
from vocal_jax.synth.render import render
from vocal_jax.synth.road import road
from vocal_jax.synth.scene import build_world
from vocal_jax.synth.worlds import Traffic, family
from vocal_jax.flow import farneback

SIZE = (620, 188)
BUSY = dataclasses.replace(family("street"), traffic=Traffic(lead=1.0, oncoming=8.0))


def _straight(n: int) -> np.ndarray:
    return geometry.chain(geometry.se3_from_6dof(np.tile([0.0, 0.0, 0.8, 0.0, 0.0, 0.0], (n - 1, 1))))


def _flow_of(points_c0: np.ndarray, motion_w: np.ndarray, pose0: np.ndarray, pose1: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Image motion (..., 2) of camera-0 points moved by the world motion ``motion_w``."""
    x_w = points_c0 @ pose0[:3, :3].T + pose0[:3, 3]
    x_w = x_w @ motion_w[:3, :3].T + motion_w[:3, 3]
    to_c1 = geometry.invert_se3(pose1)
    x_c1 = x_w @ to_c1[:3, :3].T + to_c1[:3, 3]
    p0, p1 = points_c0 @ k.T, x_c1 @ k.T
    return p1[..., :2] / p1[..., 2:] - p0[..., :2] / p0[..., 2:]


def test_plan_keeps_cars_in_their_lanes_and_clear_of_the_camera() -> None:
    poses = _straight(300)
    r = road(poses)
    cars = traffic.plan(r, BUSY, seed=1)
    lead, oncoming = cars[0], cars[1:]
    gap = lead.s - r.frame_s
    assert lead.lateral == 0.0 and gap.min() >= BUSY.traffic.lead_gap[0] - 1e-9 and gap.max() <= BUSY.traffic.lead_gap[1] + 1e-9
    assert len(oncoming) >= 5  # 8 per 100 m over 240 m
    for car in oncoming:
        assert car.lateral == -traffic.LANE_OFFSET
        assert (np.diff(car.s) < 0).all()  # towards the camera
    assert traffic.plan(r, family("street"), seed=1) == []
    # A car's pose is rigid and sits on its lane.
    pose = traffic.body_pose(oncoming[0], r, 10.5)
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-9)
    assert np.linalg.det(pose[:3, :3]) > 0


def test_a_moving_cars_flow_is_its_own_motion_not_the_cameras() -> None:
    """Farneback on the pixels of moving cars (eroded by 4 px, true flow under 20 px) agrees with
    the flow that the car's own motion plus the camera's induces, and not with the flow of the
    camera's motion alone; on the static pixels, the camera's motion explains the flow. Seen
    (seed 4, 5285 car pixels): median end-point error 0.058 px against the car's own flow, 4.69 px
    against the camera-only flow; 0.27 px on the static pixels."""
    poses = _straight(60)
    k = dataset.kitti_intrinsics(SIZE)
    seed = 4
    world = build_world(poses, seed=seed, family=BUSY)
    frames = dataset.Frames(world, poses, k, SIZE, family=BUSY, effects=CameraEffects(), seed=seed)
    best = max(range(10, 50), key=lambda i: frames.instant(i)[2].mean())  # the frame with the most car in view
    (img0, d0, moving0), (img1, _, _) = frames.instant(best), frames.instant(best + 1)
    flow = farneback(img0, img1)
    h, w = d0.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    finite = np.isfinite(d0)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T
    points = rays * np.where(finite, d0, 1.0)[..., None]
    ego = _flow_of(points, np.eye(4), poses[best], poses[best + 1], k)
    # Each car pixel belongs to the car nearest along its ray: find which, by its own render.
    own = np.full(d0.shape, np.nan)[..., None].repeat(2, -1)
    for car in frames.vehicles:
        alone = traffic.layer([car], frames.road, float(best), world)
        _, z = render(alone, poses[best], k, SIZE, sky=False)
        mine = moving0 & np.isfinite(z) & (np.abs(np.where(np.isfinite(z), z, 0) - d0) < 1e-3 * d0)
        motion = traffic.body_pose(car, frames.road, best + 1.0) @ geometry.invert_se3(traffic.body_pose(car, frames.road, float(best)))
        own[mine] = _flow_of(points[mine], motion, poses[best], poses[best + 1], k)
    core = cv2.erode(moving0.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool) & np.isfinite(own[..., 0])
    core &= np.linalg.norm(own, axis=-1) < 20
    static = ~cv2.dilate(moving0.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool) & finite & (np.linalg.norm(ego, axis=-1) < 20)
    static &= (u > 10) & (u < w - 10) & (v > 10) & (v < h - 10)
    assert core.sum() > 200, core.sum()
    err_own = np.median(np.linalg.norm(flow - own, axis=-1)[core])
    err_ego_on_cars = np.median(np.linalg.norm(flow - ego, axis=-1)[core])
    err_ego_static = np.median(np.linalg.norm(flow - ego, axis=-1)[static])
    assert err_own < 0.5, err_own
    assert err_ego_on_cars > 4 * max(err_own, err_ego_static) and err_ego_on_cars > 1.0, (err_own, err_ego_on_cars, err_ego_static)
    assert err_ego_static < 0.4, err_ego_static
