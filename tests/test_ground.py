"""Tests of vocal_jax.synth.ground: the height field and what is laid on it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vocal_jax import geometry
from vocal_jax.synth import dataset, ground, road, scene
from vocal_jax.synth.paths import car_path
from vocal_jax.synth.render import render
from vocal_jax.synth.worlds import FAMILIES


def test_road_markings_are_painted_where_the_family_puts_them() -> None:
    """On a straight road, the countryside's solid right edge line (1.75 m right of the path,
    MARKING_LIFT above the ground) shows at u = cx + fx·1.75/z on the row whose paint depth is z,
    at the paint's grey, with bare asphalt a lane's width further out; its depth is the paint's."""
    fam = dataclasses.replace(FAMILIES["countryside"], sun=None)
    edge = next(m for m in fam.markings if m.dash is None and m.lateral > 0)
    poses = geometry.chain(geometry.se3_from_6dof(np.tile([0, 0, 1.0, 0, 0, 0], (60, 1))))
    world = scene.build_world(poses, seed=1, family=fam)
    paint = world.material == scene.PAINT
    assert paint.sum() >= len(fam.markings)
    k = dataset.kitti_intrinsics()
    image, depth = render(world, poses[20], k, dataset.KITTI_SIZE)
    fx, cx, fy, cy = k[0, 0], k[0, 2], k[1, 1], k[1, 2]
    on, off = [], []
    for v in range(int(cy) + 30, int(cy) + 120, 10):
        z = (road.CAMERA_HEIGHT - ground.MARKING_LIFT) * fy / (v - cy)
        u = int(round(cx + fx * edge.lateral / z))
        on.append(image[v, u])
        off.append(image[v, u + int(fx * 1.5 / z)])
        assert depth[v, u] == pytest.approx(z, rel=0.01)
    assert abs(np.median(on) - edge.grey) <= ground.MARKING_JITTER + 1
    assert np.median(off) < fam.looks[0].mean + 30



def test_ground_height_is_the_ground_polygons_height() -> None:
    """ground_height interpolates the height field on the cells' own triangles: points sampled on
    every ground polygon get that polygon's plane height back."""
    poses = car_path(120, seed=4)
    r = road.road(poses)
    cells, height = ground.height_field(r.stations)
    polys = np.stack(ground.ground_polygons(cells, height))
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, (2, len(polys), 1))
    # A point inside each polygon (a triangle repeats its last vertex): barycentric in v0, v1, v2.
    w0, w1 = np.minimum(a, 1 - b), b * (1 - np.minimum(a, 1 - b))
    pts = w0 * polys[:, 0] + w1 * polys[:, 1] + (1 - w0 - w1) * polys[:, 2]
    np.testing.assert_allclose(ground.ground_height(pts[:, [0, 2]], height), pts[:, 1], atol=ground.PLANAR_TOL)


def test_pavement_strips_and_hatched_bars_lie_where_the_family_puts_them() -> None:
    """On a straight road (the path along +z from x = 0) the highway's pavement strips tile its
    lateral extent, PAVEMENT_LIFT above the ground, and every hatched bar spans its band and runs
    (band width) / tan(angle) along the road plus its own width, MARKING_LIFT above the ground."""
    fam = FAMILIES["highway"]
    poses = geometry.chain(geometry.se3_from_6dof(np.tile([0, 0, 1.0, 0, 0, 0], (300, 1))))
    r = road.road(poses)
    _, height = ground.height_field(r.stations)
    strips = np.stack(ground.pavement(r, fam, height))
    left, right = fam.pavement.lateral
    assert strips[..., 0].min() == pytest.approx(left) and strips[..., 0].max() == pytest.approx(right)
    edges = np.unique(np.round(strips[..., 0], 6))
    assert np.diff(edges).max() <= ground.PAVEMENT_STRIP + 1e-9
    np.testing.assert_allclose(strips[..., 1], ground.ground_height(strips.reshape(-1, 3)[:, [0, 2]], height).reshape(strips.shape[:2]) - ground.PAVEMENT_LIFT)
    bars = np.stack(ground.hatches(np.random.default_rng(0), r, fam, height))
    assert len(bars) > 10
    a, b = fam.hatch.band
    np.testing.assert_allclose(np.sort(bars[..., 0], axis=1), np.tile([a, a, b, b], (len(bars), 1)), atol=1e-6)
    run = np.ptp(bars[..., 2], axis=1)
    slant = (b - a) / np.tan(np.radians(fam.hatch.angle)) + fam.hatch.stripe / np.sin(np.radians(fam.hatch.angle))
    np.testing.assert_allclose(run, slant, rtol=1e-6)
    np.testing.assert_allclose(bars[..., 1], ground.ground_height(bars.reshape(-1, 3)[:, [0, 2]], height).reshape(bars.shape[:2]) - ground.MARKING_LIFT)
