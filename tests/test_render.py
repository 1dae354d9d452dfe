"""Tests of vocal_jax.synth.render: the polygon rasteriser, its z-buffer, clipping and sky."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vocal_jax import geometry
from vocal_jax.synth import render, scene, worlds
from vocal_jax.synth.dataset import kitti_intrinsics
from vocal_jax.synth.paths import car_path
from tests.test_texture import noise_material

K = np.array([[300.0, 0, 160.0], [0, 300.0, 60.0], [0, 0, 1]])
SIZE = (320, 120)
XZ = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0]])  # texture axes of a horizontal plane
XY = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0]])  # texture axes of a plane facing the camera


def sky(value: int = 40) -> tuple[np.ndarray, ...]:
    return tuple(np.full((16, 16), value, np.uint8) for _ in range(6))


def world_of(quads: list[list[list[float]]], axes: list[np.ndarray], *, two_sided: bool = True, mips: bool = True) -> render.Polygons:
    n = len(quads)
    return render.make_polygons(
        np.array(quads, dtype=np.float64),
        np.stack(axes),
        np.zeros(n, int),
        (noise_material(0, mips=mips),),
        sky(),
        two_sided=np.full(n, two_sided),
    )


def facing_quad(z: float, half: float = 30.0) -> list[list[float]]:
    return [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]


GROUND = [[-40.0, 1.5, -20], [40, 1.5, -20], [40, 1.5, 80], [-40, 1.5, 80]]  # wound to face up (−y)


def test_ground_plane_depth_and_sky() -> None:
    world = world_of([GROUND], [XZ], two_sided=False)
    image, depth = render.render(world, np.eye(4), K, SIZE)
    v = np.arange(SIZE[1])
    below = v > K[1, 2] + 3
    expected = 1.5 * K[1, 1] / (v[below] - K[1, 2])
    # Inside the plane's extent the depth is the analytic ray-plane intersection.
    inside = expected < 75
    np.testing.assert_allclose(depth[below][inside][:, 100:220], np.repeat(expected[inside, None], 120, 1), rtol=1e-4)
    assert np.isinf(depth[: int(K[1, 2]) - 1]).all()
    assert (image[: int(K[1, 2]) - 1] == 40).all()  # the sky's value
    assert image[-1].std() > 5  # textured ground


def test_translation_shifts_a_facing_plane_by_whole_pixels() -> None:
    """A world point keeps its appearance: moving the camera 3 px sideways shifts the image 3 px."""
    z = 10.0
    world = world_of([facing_quad(z)], [XY])
    img0, d0 = render.render(world, np.eye(4), K, SIZE)
    pose = np.eye(4)
    pose[0, 3] = 3 * z / K[0, 0]
    img1, _ = render.render(world, pose, K, SIZE)
    np.testing.assert_allclose(d0, z, rtol=1e-5)
    diff = np.abs(img1[:, :-3].astype(int) - img0[:, 3:].astype(int))
    assert diff.max() <= 1 and diff.mean() < 0.05
    assert np.abs(img1.astype(int) - img0.astype(int)).mean() > 5  # the shift is not trivial


def _reprojection_error(world: render.Polygons, pose1: np.ndarray, claimed: np.ndarray) -> float:
    """Median |frame 0 − frame 1 sampled where depth and the ``claimed`` pose send each pixel|."""
    img0, d0 = render.render(world, np.eye(4), K, SIZE)
    img1, d1 = render.render(world, pose1, K, SIZE)
    h, w = d0.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    finite = np.isfinite(d0)
    pts = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T * np.where(finite, d0, 1.0)[..., None]
    cam1 = geometry.invert_se3(claimed)
    p1 = (pts @ cam1[:3, :3].T + cam1[:3, 3]) @ K.T
    u1, v1 = (p1[..., 0] / p1[..., 2]).astype(np.float32), (p1[..., 1] / p1[..., 2]).astype(np.float32)
    warped = cv2.remap(img1, u1, v1, cv2.INTER_LINEAR)
    depth_at = cv2.remap(d1, u1, v1, cv2.INTER_NEAREST)
    valid = (u1 > 2) & (u1 < w - 3) & (v1 > 2) & (v1 < h - 3) & (np.abs(depth_at - p1[..., 2]) < 0.02 * p1[..., 2])
    valid &= cv2.erode(finite.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert valid.mean() > 0.5
    return float(np.median(np.abs(warped.astype(float) - img0)[valid]))


def test_general_motion_is_photometrically_consistent() -> None:
    """Tilted planes, camera rotation and translation: each pixel of frame 0 reappears where its
    depth and the relative pose send it in frame 1. The texture is magnified everywhere and has
    one level, so only interpolation differs; a pose 1 px off makes the error large."""
    wall = [[4.0, -6, 2], [4, -6, 40], [4, 1.5, 40], [4, 1.5, 2]]
    quads = [GROUND, wall, facing_quad(45.0, 60.0)]
    axes = [XZ, np.array([[0.0, 0, 1, 0], [0, 1, 0, 0]]), XY]
    world = render.make_polygons(np.array(quads), np.stack(axes), np.zeros(3, int), (noise_material(0, texel=0.3, mips=False),), sky())
    pose1 = geometry.se3_from_6dof(np.array([0.05, -0.01, 0.6, 0.004, 0.02, -0.003]))
    off_by_a_pixel = pose1 @ geometry.se3_from_6dof(np.array([0, 0, 0, 0, 1.0 / K[0, 0], 0]))
    assert _reprojection_error(world, pose1, pose1) <= 1.0
    assert _reprojection_error(world, pose1, off_by_a_pixel) > 4.0


def test_z_buffer_is_order_independent() -> None:
    near, far = facing_quad(5.0, 1.0), facing_quad(9.0, 3.0)
    a = world_of([near, far], [XY, XY])
    b = world_of([far, near], [XY, XY])
    img_a, depth_a = render.render(a, np.eye(4), K, SIZE)
    img_b, depth_b = render.render(b, np.eye(4), K, SIZE)
    np.testing.assert_array_equal(img_a, img_b)
    np.testing.assert_array_equal(depth_a, depth_b)
    assert depth_a[60, 160] == pytest.approx(5.0) and depth_a[60, 160 + 75] == pytest.approx(9.0)


def test_near_plane_clipping_of_geometry_behind_the_camera() -> None:
    """A plane passing beside and behind the camera is clipped, not wrapped through infinity."""
    wall = [[2.0, -5, -30], [2, -5, 30], [2, 3, 30], [2, 3, -30]]
    world = world_of([wall], [np.array([[0.0, 0, 1, 0], [0, 1, 0, 0]])])
    _, depth = render.render(world, np.eye(4), K, SIZE)
    u = np.arange(SIZE[0])
    right = u > K[0, 2] + 3
    expected = 2.0 * K[0, 0] / (u[right] - K[0, 2])
    ok = expected < 29.0
    np.testing.assert_allclose(depth[60, right][ok], expected[ok], rtol=1e-4)
    assert np.isinf(depth[60, : int(K[0, 2]) - 1]).all()


def test_one_sided_polygons_are_culled_from_behind() -> None:
    behind = [[-1.0, 0.5, 5], [1, 0.5, 5], [1, 0.5, 7], [-1, 0.5, 7]]  # normal −y: seen from above only
    seen_from_below = np.eye(4)
    seen_from_below[1, 3] = 1.0
    one = world_of([behind], [XZ], two_sided=False)
    two = world_of([behind], [XZ], two_sided=True)
    assert np.isfinite(render.render(one, np.eye(4), K, SIZE)[1]).any()
    assert np.isinf(render.render(one, seen_from_below, K, SIZE)[1]).all()
    assert np.isfinite(render.render(two, seen_from_below, K, SIZE)[1]).any()


def test_empty_world_is_all_sky() -> None:
    world = render.make_polygons(np.zeros((0, 4, 3)), np.zeros((0, 2, 4)), np.zeros(0, int), (noise_material(0),), sky(77))
    image, depth = render.render(world, geometry.se3_from_6dof(np.array([1.0, 2, 3, 0.1, 0.7, -0.2])), K, SIZE)
    assert (image == 77).all() and np.isinf(depth).all()


def test_bad_input_messages() -> None:
    with pytest.raises(ValueError, match="degenerate"):
        world_of([[[0.0, 0, 5], [1, 0, 5], [2, 0, 5], [3, 0, 5]]], [XY])
    with pytest.raises(ValueError, match="texture axes"):
        world_of([facing_quad(5.0)], [XZ])  # axes x, z on a plane of constant z
    with pytest.raises(ValueError, match=r"\(P, 4, 3\)"):
        render.make_polygons(np.zeros((2, 3, 3)), np.zeros((2, 2, 4)), np.zeros(2, int), (noise_material(0),), sky())
    world = world_of([facing_quad(5.0)], [XY])
    with pytest.raises(ValueError, match="pose"):
        render.render(world, np.eye(3), K, SIZE)


@pytest.mark.parametrize("family", ["street", "downtown", "countryside"])
def test_a_window_is_the_full_frames_pixels_bit_for_bit(family: str) -> None:
    size = (400, 160)
    k = kitti_intrinsics(size)
    poses = car_path(30, seed=4)
    world = scene.build_world(poses, seed=4, family=worlds.family(family))
    windows = [(152, 32, 96, 96), (0, 0, 37, 160), (350, 120, 50, 40), (3, 77, 394, 5), (0, 0, 400, 160)]
    for i in (0, 17, 29):
        for with_sky in (True, False):
            image, depth = render.render(world, poses[i], k, size, sky=with_sky)
            for left, top, w, h in windows:
                part, part_depth = render.render(world, poses[i], k, size, sky=with_sky, window=(left, top, w, h))
                assert part.shape == (h, w)
                np.testing.assert_array_equal(part, image[top : top + h, left : left + w])
                np.testing.assert_array_equal(part_depth, depth[top : top + h, left : left + w])


def test_a_window_must_lie_in_the_frame() -> None:
    world = world_of([facing_quad(5.0)], [np.array([[1.0, 0, 0, 0], [0, 1, 0, 0]])])
    k = np.array([[100.0, 0, 160], [0, 100, 60], [0, 0, 1]])
    for bad in [(-1, 0, 10, 10), (0, 0, 321, 10), (300, 100, 30, 10), (0, 0, 0, 5)]:
        with pytest.raises(ValueError, match="does not lie in the 320×120 frame"):
            render.render(world, np.eye(4), k, SIZE, window=bad)
