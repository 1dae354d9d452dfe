"""Tests of vocal_jax.synth.scene: the street world around a path and its clearance guarantee."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vocal_jax import geometry
from vocal_jax.synth import dataset, ground, road, scene
from vocal_jax.synth.paths import car_path
from vocal_jax.synth.render import render
from vocal_jax.synth.worlds import FAMILIES


def test_same_seed_same_world() -> None:
    poses = car_path(30, seed=1)
    a, b, c = scene.build_world(poses, seed=4), scene.build_world(poses, seed=4), scene.build_world(poses, seed=5)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.materials[0].levels[0], b.materials[0].levels[0])
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_polygon_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    quad = np.array([[0.0, 0, 0], [4, 0, 1], [4, 3, 1], [0, 3, 0]])  # a tilted rectangle
    tri = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 2, 0]])
    s = np.linspace(0, 1, 401)
    u, v = np.meshgrid(s, s)
    for poly in (quad, tri):
        a, b, c, d = poly
        dense = ((1 - u) * (1 - v))[..., None] * a + (u * (1 - v))[..., None] * b + (u * v)[..., None] * c + ((1 - u) * v)[..., None] * d
        dense = dense.reshape(-1, 3)
        points = rng.uniform(-3, 6, size=(50, 3))
        brute = np.linalg.norm(points[:, None] - dense[None], axis=2).min(axis=1)
        np.testing.assert_allclose(scene.polygon_distance(poly, points), brute, atol=0.02)


def _loop_path() -> np.ndarray:
    """A figure of eight of 8 m radius at 5 m/s: each lap's inner side is the other lap's outer."""
    rel = np.zeros((199, 6))
    rel[:, 2] = 0.5
    rel[:, 4] = 0.5 / 8.0
    rel[100:, 4] *= -1
    return geometry.chain(geometry.se3_from_6dof(rel))


def test_no_geometry_near_a_tight_loop() -> None:
    """Every polygon, sampled on a 60×60 grid, keeps the clearance from the densified path (the
    ground and its markings the ground's)."""
    poses = _loop_path()
    world = scene.build_world(poses, seed=3)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    path = np.concatenate([p + np.linspace(0, 1, 20, endpoint=False)[:, None] * (q - p) for p, q in zip(poses[:-1, :3, 3], poses[1:, :3, 3])])
    assert steps.max() / 20 < 0.05  # path sampled every 5 cm
    tree = cKDTree(path)
    s = np.linspace(0, 1, 60)
    u, v = (w.ravel()[:, None] for w in np.meshgrid(s, s))
    nearest = []
    for a, b, c, d in world.vertices:
        pts = (1 - u) * (1 - v) * a + u * (1 - v) * b + u * v * c + (1 - u) * v * d
        nearest.append(tree.query(pts)[0].min())
    nearest = np.array(nearest)
    ground = np.isin(world.material, (scene.GROUND, scene.PAINT))  # road markings lie on the ground
    assert (~ground).sum() > 30  # there are facades and objects to check
    # Grid spacing on the largest polygon (a 25 m facade) bounds the sampling error.
    tol = np.linalg.norm(world.vertices[:, 0] - world.vertices[:, 2], axis=1).max() / 59
    assert nearest[~ground].min() >= scene.CLEARANCE - tol
    assert nearest[ground].min() >= scene.GROUND_CLEARANCE - tol


def test_level_ground_under_a_tilted_first_camera() -> None:
    """Ground is built level with the cameras' mean "down", not with the world axes."""
    tilt = geometry.se3_from_6dof(np.array([0, 0, 0, 0.2, 0, 0.1]))
    poses = tilt @ geometry.chain(geometry.se3_from_6dof(np.tile([0, 0, 1.0, 0, 0, 0], (30, 1))))
    world = scene.build_world(poses, seed=0)
    ground = world.material == scene.GROUND
    down = poses[:, :3, 1].mean(axis=0)
    np.testing.assert_allclose(world.plane[ground, :3], np.broadcast_to(-down, (ground.sum(), 3)), atol=2e-3)
    # The camera rides CAMERA_HEIGHT above it.
    k = dataset.kitti_intrinsics((320, 96))
    _, depth = render(world, poses[10], k, (320, 96))
    v = 95
    assert depth[v, 160] == pytest.approx(road.CAMERA_HEIGHT * k[1, 1] / (v - k[1, 2]), rel=0.02)


def test_depth_varies_from_road_to_sky() -> None:
    poses = car_path(200, seed=2)
    world = scene.build_world(poses, seed=2)
    k = dataset.kitti_intrinsics()
    depths = np.concatenate([render(world, poses[i], k, dataset.KITTI_SIZE)[1].ravel() for i in (0, 60, 120)])
    bins = np.histogram(np.where(np.isinf(depths), 1e9, depths), bins=[0, 10, 30, 1e5, np.inf])[0] / depths.size
    assert (bins > 0.05).all(), bins  # near road and objects, facades, far geometry, sky


def test_a_highway_has_asphalt_between_verges_and_rails_beyond_them() -> None:
    """On a straight highway road the lane's pixels show the pavement (its depth is that of a
    plane PAVEMENT_LIFT above the ground), the verge between the asphalt's edge and the rail
    shows the ground (grass) at the ground's depth, the right rail stands where the family puts
    it, and the rail's metal has detail across its height only."""
    fam = dataclasses.replace(FAMILIES["highway"], sun=None, traffic=dataclasses.replace(FAMILIES["highway"].traffic, lead=0.0, oncoming=0.0))
    poses = geometry.chain(geometry.se3_from_6dof(np.tile([0, 0, 1.0, 0, 0, 0], (60, 1))))
    world = scene.build_world(poses, seed=1, family=fam)
    k = dataset.kitti_intrinsics()
    _, depth = render(world, poses[20], k, dataset.KITTI_SIZE)
    fx, cx, fy, cy = k[0, 0], k[0, 2], k[1, 1], k[1, 2]
    edge = fam.pavement.lateral[1]
    rail = world.vertices[world.material == scene.RAIL]
    right = rail[rail[..., 0].mean(axis=1) > 0]  # the path runs along +z from x = 0
    assert fam.barrier.right[0] <= np.median(right[..., 0]) <= fam.barrier.right[1]
    tall = right[..., 1].max(axis=1) - right[..., 1].min(axis=1) - scene.FOOT  # the ground is level here
    assert fam.barrier.height[0] - 1e-6 <= tall.min() and tall.max() <= fam.barrier.height[1] + 1e-6
    for v in range(int(cy) + 40, int(cy) + 120, 20):
        z_lane = (road.CAMERA_HEIGHT - ground.PAVEMENT_LIFT) * fy / (v - cy)
        assert depth[v, int(round(cx + fx * 0.8 / z_lane))] == pytest.approx(z_lane, rel=1e-3)
        z_verge = road.CAMERA_HEIGHT * fy / (v - cy)
        lateral = 0.5 * (edge + np.median(right[..., 0]))
        assert depth[v, int(round(cx + fx * lateral / z_verge))] == pytest.approx(z_verge, rel=1e-3)
    metal = world.materials[scene.RAIL].levels[0].astype(float)
    assert metal.std(axis=1).max() < 4.0 < metal.mean(axis=1).std()
    assert (world.material == scene.PAINT).sum() > len(fam.markings)  # the hatched stretches


