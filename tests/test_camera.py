"""The camera effects do what they claim, measured on rendered frames, and move Farneback's
error as brightness constancy says they must."""

from __future__ import annotations

import numpy as np
import pytest

from vocal_jax import geometry
from vocal_jax.data import kitti
from vocal_jax.synth import camera, scene, dataset, worlds
from vocal_jax.synth.paths import car_path
from vocal_jax.synth.render import render
from vocal_jax.flow import farneback

SIZE = (320, 120)


def _frames(root, **effects):
    dataset.synthesize(root, ["00"], frames=6, seed=3, size=SIZE, progress=False, effects=camera.CameraEffects(**effects))
    seq = kitti.open_sequence(root, "00")
    return np.stack([kitti.read_image(p) for p in seq.images]).astype(np.float64), seq.poses


def test_effects_off_leave_the_render_and_effects_keep_the_world(tmp_path):
    plain, poses = _frames(tmp_path / "a")
    again, _ = _frames(tmp_path / "b", exposure=0.0, vignette=0.0, noise=0.0)
    np.testing.assert_array_equal(again, plain)
    noisy, noisy_poses = _frames(tmp_path / "c", exposure=0.1, vignette=0.2, noise=3.0)
    np.testing.assert_array_equal(noisy_poses, poses)  # the same drive
    assert np.corrcoef(noisy.ravel(), plain.ravel())[0, 1] > 0.9  # the same world
    np.testing.assert_array_equal(_frames(tmp_path / "d", exposure=0.1, vignette=0.2, noise=3.0)[0], noisy)  # seeded


def test_vignetting_darkens_the_corners_by_the_fraction_asked(tmp_path):
    plain, _ = _frames(tmp_path / "a")
    dim, _ = _frames(tmp_path / "b", vignette=0.4)
    lit = plain > 40
    ratio = np.where(lit, dim / np.maximum(plain, 1), np.nan)
    corner = np.nanmedian(np.concatenate([ratio[:, :4, :4].ravel(), ratio[:, -4:, -4:].ravel()]))
    centre = np.nanmedian(ratio[:, 58:62, 158:162])
    assert centre == pytest.approx(1.0, abs=0.02) and corner == pytest.approx(0.6, abs=0.03)


def test_exposure_walks_the_gain_under_auto_exposure_and_noise_has_its_sigma(tmp_path):
    effects = camera.CameraEffects(exposure=0.05)
    g = camera.gains(effects, 4000, np.random.default_rng(0))
    steps = np.diff(np.log(g))[(g[1:] > 0.5) & (g[1:] < 2.0) & (g[:-1] > 0.5) & (g[:-1] < 2.0)]
    assert g[0] == 1.0 and steps.std() == pytest.approx(0.05, rel=0.1) and g.min() >= 0.5 and g.max() <= 2.0
    # Auto-exposure: log gain stays near 0 with the AR(1) process's stationary spread.
    rho = camera.AUTO_EXPOSURE_RHO
    assert np.log(g).std() == pytest.approx(0.05 / np.sqrt(1 - rho**2), rel=0.25)
    plain, _ = _frames(tmp_path / "a")
    bright, _ = _frames(tmp_path / "b", exposure=0.1)
    expected = camera.gains(camera.CameraEffects(exposure=0.1), 6, np.random.default_rng([dataset.sequence_seed(3, "00"), dataset.EFFECTS_STREAM]))
    unclipped = (plain > 10) & (plain < 100)
    measured = [np.median((bright[k] / plain[k])[unclipped[k]]) for k in range(6)]
    np.testing.assert_allclose(measured, expected, rtol=0.02)
    noisy, _ = _frames(tmp_path / "c", noise=4.0)
    inside = (plain > 20) & (plain < 235)
    assert np.std((noisy - plain)[inside]) == pytest.approx(4.0, rel=0.1)


def test_a_gain_change_between_frames_moves_farneback_error_as_brightness_constancy_says():
    """Farneback assumes a point keeps its brightness: a gain step between the two frames of a
    pair adds error, more for a larger step, while the same gain on both frames changes little.
    Farneback's polynomial fits are fairly tolerant of gain: seen here, the median end-point
    error is 0.190 px with equal gains, 0.185 / 0.192 / 0.262 / 0.736 px for steps of
    5 / 15 / 40 / 100 %."""
    rel = np.tile([0.0, 0.0, 0.6, 0.0, 0.01, 0.0], (30, 1))
    poses = geometry.chain(geometry.se3_from_6dof(rel))
    k = dataset.kitti_intrinsics((620, 188))
    world = scene.build_world(poses, seed=13, family=scene.FAMILIES["textured"])  # texture on every pixel
    (img0, d0), (img1, _) = render(world, poses[15], k, (620, 188)), render(world, poses[16], k, (620, 188))
    h, w = d0.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    ray = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T
    to_next = geometry.invert_se3(geometry.relative_motions(poses[15:17])[0])
    finite = np.isfinite(d0)
    x = np.where(finite[..., None], ray * np.where(finite, d0, 1.0)[..., None], ray) @ to_next[:3, :3].T
    x = x + np.where(finite[..., None], to_next[:3, 3], 0.0)
    p = x @ k.T
    truth = p[..., :2] / p[..., 2:] - np.stack([u, v], -1)
    inside = (np.linalg.norm(truth, axis=-1) < 15) & (u > 20) & (u < w - 20) & (v > 20) & (v < h - 20)

    def median_error(gain0: float, gain1: float) -> float:
        f = farneback(*(camera.apply(img, gain=g, falloff=None, noise=0.0, rng=np.random.default_rng(0)) for img, g in ((img0, gain0), (img1, gain1))))
        return float(np.median(np.linalg.norm(f - truth, axis=-1)[inside]))

    same = median_error(1.0, 1.0)
    steps = [median_error(1.0, g) for g in (1.05, 1.15, 1.4, 2.0)]
    common = median_error(1.3, 1.3)
    assert same < 0.3
    assert abs(steps[0] - same) < 0.1 * same, (same, steps)  # 5 %: within Farneback's own scatter
    assert steps[1] < steps[2] < steps[3] and steps[3] > 3 * same, (same, steps)
    assert abs(common - same) < 0.1 * same, (same, common)  # a common gain is not motion


def test_pose_at_interpolates_and_the_shutter_is_centred() -> None:
    rel = np.tile([0.02, 0.0, 1.0, 0.0, 0.04, 0.0], (3, 1))
    poses = geometry.chain(geometry.se3_from_6dof(rel))
    np.testing.assert_allclose(camera.pose_at(poses, 2.0), poses[2], atol=1e-12)
    half = camera.pose_at(poses, 1.5)
    np.testing.assert_allclose(geometry.relative_6dof(np.stack([poses[1], half]))[0], 0.5 * rel[0], atol=1e-12)
    np.testing.assert_allclose(camera.pose_at(poses, -0.5), poses[0] @ geometry.se3_from_6dof(-0.5 * rel[0]), atol=1e-12)
    times = camera.shutter_samples(0.02)
    assert len(times) % 2 == 1 and times[len(times) // 2] == 0.0 and times.max() == pytest.approx(0.1) and times.min() == pytest.approx(-0.1)


def test_motion_blur_smears_where_the_image_moves_fast() -> None:
    """A 20 ms shutter at 1.5 m/frame smears by ±10 % of each pixel's flow: the change it makes
    to a frame grows with the flow (near facades and road), and is nil where nothing moves.
    Seen: mean |change| 0.13 grey levels where the flow is under 1 px, 4.6 where it is 15–60 px."""
    rel = np.tile([0.0, 0.0, 1.5, 0.0, 0.0, 0.0], (20, 1))
    poses = geometry.chain(geometry.se3_from_6dof(rel))
    k = dataset.kitti_intrinsics(SIZE)
    world = scene.build_world(poses, seed=5)
    fam = scene.FAMILIES["street"]
    sharp = dataset.Frames(world, poses, k, SIZE, family=fam, effects=camera.CameraEffects(), seed=5)
    blurred = dataset.Frames(world, poses, k, SIZE, family=fam, effects=camera.CameraEffects(shutter=0.02), seed=5)
    (a, depth, _), (b, _, _) = sharp(10), blurred(10)
    flow = np.linalg.norm(geometry.rigid_flow(depth, geometry.relative_motions(poses[10:12])[0], k)[0], axis=-1)
    change = np.abs(a.astype(float) - b.astype(float))
    slow, fast = change[flow < 1.0].mean(), change[(flow > 15) & (flow < 60)].mean()
    assert slow < 1.0 and fast > 4 * max(slow, 0.5), (slow, fast)


def test_lens_distortion_is_rectified_away_leaving_only_resampling() -> None:
    """A KITTI-like barrel lens (k1 −0.25, k2 0.08) moves the image corners by tens of pixels; its
    rectification (OpenCV's, same K) brings the frame back to the pinhole frame but for the
    blur of two bilinear resamplings, and Farneback's flow on it stays within 0.1 px of the
    flow on pinhole frames. Seen: the corner moves 71 px; median |rectified − pinhole| 2 grey
    levels; Farneback's median end-point error 0.191 px on pinhole frames, 0.201 px through the lens."""
    rel = np.tile([0.0, 0.0, 0.6, 0.0, 0.01, 0.0], (30, 1))
    poses = geometry.chain(geometry.se3_from_6dof(rel))
    k = dataset.kitti_intrinsics((620, 188))
    world = scene.build_world(poses, seed=13, family=scene.FAMILIES["textured"])  # texture on every pixel
    (img0, d0), (img1, _) = render(world, poses[15], k, (620, 188)), render(world, poses[16], k, (620, 188))
    maps = camera.lens_maps(k, (-0.25, 0.08), (620, 188))
    h, w = d0.shape
    shift = np.linalg.norm(maps[0] - np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1), axis=-1)
    assert shift[0, 0] > 20 and shift[h // 2, w // 2] < 0.01
    lens0, lens1 = camera.through_lens(img0, maps), camera.through_lens(img1, maps)
    inner = (slice(10, h - 10), slice(10, w - 10))
    assert np.median(np.abs(lens0.astype(float) - img0)[inner]) < 4
    truth = geometry.rigid_flow(d0, geometry.relative_motions(poses[15:17])[0], k)[0]
    ok = np.zeros((h, w), bool)
    ok[inner] = True
    ok &= np.linalg.norm(truth, axis=-1) < 15
    ideal = np.median(np.linalg.norm(farneback(img0, img1) - truth, axis=-1)[ok])
    through = np.median(np.linalg.norm(farneback(lens0, lens1) - truth, axis=-1)[ok])
    assert abs(through - ideal) < 0.1, (ideal, through)


def test_a_window_of_the_frames_has_every_camera_effect_of_the_full_frames_bit_for_bit() -> None:
    size = (400, 160)
    k = dataset.kitti_intrinsics(size)
    poses = car_path(5, seed=2)
    fam = worlds.family("countryside")
    world = scene.build_world(poses, seed=2, family=fam)
    effects = camera.CameraEffects(exposure=0.05, vignette=0.25, noise=2.5, shutter=0.01, distortion=(-0.25, 0.08))
    full = dataset.Frames(world, poses, k, size, family=fam, effects=effects, seed=9)
    frames = [full(i) for i in range(len(poses))]
    for window in [(120, 8, 160, 144), (0, 0, 50, 40), (350, 100, 50, 60)]:
        part = dataset.Frames(world, poses, k, size, family=fam, effects=effects, seed=9, window=window)
        left, top, w, h = window
        assert part.source != window  # the lens reads beyond the window: a larger part is rendered
        for i, (image, depth, moving) in enumerate(frames):
            got = part(i)
            for a, b in zip(got, (image, depth, moving)):
                np.testing.assert_array_equal(a, b[top : top + h, left : left + w])


def test_through_lens_and_apply_on_a_window_cut_the_full_frames_result() -> None:
    size = (200, 90)
    k = dataset.kitti_intrinsics(size)
    maps = camera.lens_maps(k, (-0.3, 0.1), size)
    ideal = np.random.default_rng(0).integers(0, 256, (size[1], size[0]), dtype=np.uint8)
    full = camera.through_lens(ideal, maps)
    effects = camera.CameraEffects(vignette=0.3, noise=3.0)
    falloff = camera.vignetting(effects, size)
    shot = camera.apply(full, gain=1.2, falloff=falloff, noise=effects.noise, rng=np.random.default_rng(5))
    for left, top, w, h in [(60, 20, 80, 50), (0, 0, 30, 90), (170, 60, 30, 30)]:
        sl, st, sw, sh = camera.lens_source(maps, (left, top, w, h), size)
        part = camera.through_lens(ideal[st : st + sh, sl : sl + sw], maps, window=(left, top, w, h))
        np.testing.assert_array_equal(part, full[top : top + h, left : left + w])
        cut = camera.apply(part, gain=1.2, falloff=falloff, noise=effects.noise, rng=np.random.default_rng(5), window=(left, top, w, h), size=size)
        np.testing.assert_array_equal(cut, shot[top : top + h, left : left + w])
    with pytest.raises(ValueError, match="lens_source"):
        camera.through_lens(ideal[:10, :10], maps, window=(60, 20, 80, 50))
