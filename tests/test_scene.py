"""Tests of vocal_jax.synth.scene: the street world around a path and its clearance guarantee."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vocal_jax import geometry
from vocal_jax.synth import dataset, road, scene
from vocal_jax.synth.paths import car_path
from vocal_jax.synth.render import render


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
    """Every polygon, sampled on a 60×60 grid, keeps the clearance from the densified path."""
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
    ground = world.material == scene.GROUND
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
