"""Farneback with docs/conventions.md §3's values, the 224 window, resizing, and the on-device noise view."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import smooth_texture
from vocal_jax import flow


def test_farneback_parameters():
    p = flow.FarnebackParams()
    assert (p.pyr_scale, p.levels, p.winsize, p.iterations, p.poly_n, p.poly_sigma, p.flags) == (0.5, 3, 15, 3, 5, 1.2, 0)


def test_non_default_farneback_params_reach_opencv():
    """Every FarnebackParams field is what OpenCV is called with: non-default values, compared
    with cv2.calcOpticalFlowFarneback called directly (bit for bit)."""
    rng = np.random.default_rng(4)
    a = smooth_texture(rng, 120, 160)
    b = cv2.warpAffine(a, np.float32([[1, 0, 2.3], [0, 1, -1.1]]), (160, 120), borderMode=cv2.BORDER_REFLECT)
    default = flow.farneback(a, b)
    for change in (dict(winsize=9), dict(pyr_scale=0.7), dict(levels=0), dict(iterations=6), dict(poly_n=7, poly_sigma=1.5), dict(flags=cv2.OPTFLOW_FARNEBACK_GAUSSIAN)):
        params = flow.FarnebackParams(**change)
        direct = cv2.calcOpticalFlowFarneback(
            a, b, None, params.pyr_scale, params.levels, params.winsize, params.iterations, params.poly_n, params.poly_sigma, params.flags
        )
        got = flow.farneback(a, b, params)
        np.testing.assert_array_equal(got, direct, err_msg=str(change))
        assert not np.array_equal(got, default), f"{change} changes the flow"
        spec = flow.FlowWindow("crop_resize", crop=96, size=32)
        np.testing.assert_array_equal(flow.pair_flow(a, b, spec, params), flow.window(direct, spec), err_msg=str(change))


def test_farneback_recovers_a_known_shift():
    big = smooth_texture(np.random.default_rng(0), 200, 300)
    shift = np.float32([[1, 0, 1.75], [0, 1, -0.5]])  # content moves right 1.75, up 0.5
    moved = cv2.warpAffine(big, shift, (300, 200), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    f = flow.farneback(big, moved)[40:-40, 40:-40]
    np.testing.assert_allclose(np.median(f.reshape(-1, 2), axis=0), [1.75, -0.5], atol=0.05)


def test_center_crop_anchor():
    h, w = 376, 1241
    field = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).astype(np.float32)  # (x, y) per pixel
    crop = flow.center_crop(field, 224)
    assert crop.shape == (224, 224, 2)
    assert tuple(crop[0, 0]) == ((w - 224) // 2, (h - 224) // 2)
    with pytest.raises(ValueError, match="cannot crop 224×224 from a 200×100"):
        flow.center_crop(np.zeros((100, 200, 2)), 224)


def test_resize_scales_the_vectors():
    field = np.broadcast_to(np.float32([3.0, 2.0]), (50, 100, 2)).copy()
    out = flow.resize_flow(field, 50, 25)
    assert out.shape == (25, 50, 2)
    np.testing.assert_allclose(out[..., 0], 1.5, rtol=1e-6)
    np.testing.assert_allclose(out[..., 1], 1.0, rtol=1e-6)
    up = flow.resize_flow(field, 200, 100)
    np.testing.assert_allclose(up[..., 0], 6.0, rtol=1e-6)


def test_window_modes():
    field = np.random.default_rng(1).normal(size=(300, 400, 2)).astype(np.float32)
    assert flow.window(field, flow.FlowWindow()).shape == (224, 224, 2)
    np.testing.assert_array_equal(flow.window(field, flow.FlowWindow()), flow.center_crop(field))
    assert flow.window(field, flow.FlowWindow("resize", size=64)).shape == (64, 64, 2)
    small = flow.window(field, flow.FlowWindow("crop_resize", crop=128, size=64))
    np.testing.assert_allclose(small, flow.resize_flow(np.ascontiguousarray(flow.center_crop(field, 128)), 64, 64))
    with pytest.raises(ValueError, match="must equal the crop"):
        flow.FlowWindow("crop", crop=224, size=64)
    with pytest.raises(ValueError, match="flow mode"):
        flow.FlowWindow("stretch")


def test_augment_is_keyed_gaussian_noise():
    x = jnp.zeros((64, 32, 32, 2))
    a = jax.jit(flow.augment)(jax.random.key(0), x)
    b = jax.jit(flow.augment)(jax.random.key(0), x)
    c = jax.jit(flow.augment)(jax.random.key(1), x)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert abs(float(a.mean())) < 2e-3 and float(a.std()) == pytest.approx(0.05, rel=0.02)
    assert flow.augment(jax.random.key(0), x.astype(jnp.bfloat16)).dtype == jnp.bfloat16
    np.testing.assert_allclose(flow.augment(jax.random.key(0), x + 3.0) - 3.0, a, atol=1e-6)


def _plane_flow(motion: np.ndarray, *, size: int = 33, focal: float = 40.0, depth: float = 10.0) -> np.ndarray:
    """Exact dense flow of the plane z = depth for a camera (principal point at the window
    centre) moving by ``motion`` (x, y, z, roll, pitch, yaw): the independent route."""
    from vocal_jax import geometry

    c = (size - 1) / 2
    u, v = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
    points = np.stack([(u - c) / focal * depth, (v - c) / focal * depth, np.full(u.shape, depth)], axis=-1)
    to_next = geometry.invert_se3(geometry.se3_from_6dof(motion))
    moved = points @ to_next[:3, :3].T + to_next[:3, 3]
    return np.stack([focal * moved[..., 0] / moved[..., 2] + c - u, focal * moved[..., 1] / moved[..., 2] + c - v], axis=-1)


def test_mirrored_flow_is_the_flow_of_the_mirrored_motion():
    from vocal_jax import geometry

    rng = np.random.default_rng(3)
    for _ in range(5):
        motion = np.concatenate([rng.normal(scale=0.3, size=3), rng.normal(scale=0.05, size=3)])
        np.testing.assert_allclose(flow.mirror_flow(_plane_flow(motion)), _plane_flow(geometry.mirror_6dof(motion)), atol=1e-9)
    # and a batch of windows: each mirrored on its own
    batch = np.stack([_plane_flow(np.array([0.2, 0, 1.0, 0, 0.02, 0])), _plane_flow(np.array([-0.1, 0, 0.5, 0, -0.03, 0.01]))])
    np.testing.assert_array_equal(flow.mirror_flow(batch)[1], flow.mirror_flow(batch[1]))
