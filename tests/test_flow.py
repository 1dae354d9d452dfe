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
    with cv2.calcOpticalFlowFarneback called directly (bit for bit), on frames large enough for
    every pyramid level asked for."""
    rng = np.random.default_rng(4)
    a = smooth_texture(rng, 256, 320)
    b = cv2.warpAffine(a, np.float32([[1, 0, 2.3], [0, 1, -1.1]]), (320, 256), borderMode=cv2.BORDER_REFLECT)
    default = flow.farneback(a, b)
    for change in (dict(winsize=9), dict(pyr_scale=0.7), dict(levels=0), dict(iterations=6), dict(poly_n=7, poly_sigma=1.5), dict(flags=cv2.OPTFLOW_FARNEBACK_GAUSSIAN)):
        params = flow.FarnebackParams(**change)
        direct = cv2.calcOpticalFlowFarneback(
            a, b, None, params.pyr_scale, params.levels, params.winsize, params.iterations, params.poly_n, params.poly_sigma, params.flags
        )
        got = flow.farneback(a, b, params)
        np.testing.assert_array_equal(got, direct, err_msg=str(change))
        assert not np.array_equal(got, default), f"{change} changes the flow"
        window = flow.FlowWindow("crop_resize", crop=96, size=32, margin=10_000)  # the region: the whole frame
        np.testing.assert_array_equal(flow.pair_flow(a, b, window, params), flow.cut_window(direct, window), err_msg=str(change))


def test_small_frames_get_every_pyramid_level():
    """docs/conventions.md §3: on frames under flow.pyramid_side() px a side OpenCV would build
    fewer levels than asked (levels 3 and 2 then agree bit for bit); farneback grows them by copies
    of their edges (rows above, columns on both sides) first. So a displacement that only the
    coarsest level reaches is found on a 188-row frame as on a frame tall enough, and the frame's
    own rows and columns get exactly OpenCV's flow of the grown frames."""
    rng = np.random.default_rng(7)
    tall = smooth_texture(rng, 320, 320)
    shift = np.float32([[1, 0, 16.0], [0, 1, 8.0]])  # 18 px: beyond a two-level pyramid's reach
    moved = cv2.warpAffine(tall, shift, (320, 320), borderMode=cv2.BORDER_REFLECT)
    a, b = tall[100:288, 40:280], moved[100:288, 40:280]  # 188 × 240: the default's half-resolution region
    p3, p2 = flow.FarnebackParams(), flow.FarnebackParams(levels=2)
    capped = [cv2.calcOpticalFlowFarneback(a, b, None, p.pyr_scale, p.levels, p.winsize, p.iterations, p.poly_n, p.poly_sigma, p.flags) for p in (p3, p2)]
    np.testing.assert_array_equal(capped[0], capped[1])  # OpenCV alone: the third level is dropped
    got = flow.farneback(a, b)
    assert got.shape == (188, 240, 2) and got.dtype == np.float32
    grown = [cv2.copyMakeBorder(f, 256 - 188, 0, 8, 8, cv2.BORDER_REPLICATE) for f in (a, b)]
    direct = cv2.calcOpticalFlowFarneback(*grown, None, p3.pyr_scale, p3.levels, p3.winsize, p3.iterations, p3.poly_n, p3.poly_sigma, p3.flags)
    np.testing.assert_array_equal(got, direct[256 - 188 :, 8:248])
    inner = (slice(40, 150), slice(40, 200))
    err_got = np.abs(got[inner] - [16.0, 8.0]).mean()
    err_capped = np.abs(capped[0][inner] - [16.0, 8.0]).mean()
    full = flow.farneback(tall, moved)[100:288, 40:280][inner]  # the frame tall enough, no growing needed
    assert err_got < 0.05 and err_capped > 1.0, (err_got, err_capped)  # measured: 0.004 px against 2.96
    assert err_got < 2.0 * np.abs(full - [16.0, 8.0]).mean() + 0.01, (err_got, np.abs(full - [16.0, 8.0]).mean())
    np.testing.assert_array_equal(flow.farneback(tall, moved), cv2.calcOpticalFlowFarneback(tall, moved, None, 0.5, 3, 15, 3, 5, 1.2, 0))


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
    assert flow.cut_window(field, flow.FlowWindow()).shape == (224, 224, 2)
    np.testing.assert_array_equal(flow.cut_window(field, flow.FlowWindow()), flow.center_crop(field))
    assert flow.cut_window(field, flow.FlowWindow("resize", size=64)).shape == (64, 64, 2)
    small = flow.cut_window(field, flow.FlowWindow("crop_resize", crop=128, size=64))
    np.testing.assert_allclose(small, flow.resize_flow(np.ascontiguousarray(flow.center_crop(field, 128)), 64, 64))
    with pytest.raises(ValueError, match="must equal the crop"):
        flow.FlowWindow("crop", crop=224, size=64)
    with pytest.raises(ValueError, match="flow mode"):
        flow.FlowWindow("stretch")


def test_a_window_reaching_below_the_centre_square():
    """docs/conventions.md §3: ``below`` rows more under the centre square, its top-left corner
    the square's; ``crop_resize`` keeps the window's aspect."""
    field = np.random.default_rng(2).normal(size=(300, 400, 2)).astype(np.float32)
    tall = flow.FlowWindow("crop", 128, 128, below=40)
    assert tall.shape == (168, 128) and tall.corner(300, 400) == (86, 136)
    np.testing.assert_array_equal(flow.cut_window(field, tall), field[86 : 86 + 168, 136 : 136 + 128])
    small = flow.FlowWindow("crop_resize", 128, 64, below=40)
    assert small.shape == (84, 64)
    np.testing.assert_allclose(flow.cut_window(field, small), flow.resize_flow(np.ascontiguousarray(field[86:254, 136:264]), 64, 84))
    # The region reaches the window's new bottom edge plus the margin (snapped, clipped).
    top, bottom, left, right = tall.region(300, 400)
    square = flow.FlowWindow("crop", 128, 128).region(300, 400)
    assert (top, left, right) == (square[0], square[2], square[3])
    assert bottom == 288  # 86 + 168 + 32 = 286, up to the 8 px grid
    # The corner moves up by half of what the frame loses: a 207-row frame still holds the
    # window (rows 39–206), a 206-row one does not; it is refused before any work.
    assert tall.fits(207, 400) and not tall.fits(206, 400)
    with pytest.raises(flow.WindowError, match=r"400×206, smaller than the 128×168 \(40 rows below the centre square\) flow window \(data.crop / data.crop_below"):
        tall.check_frames((400, 206), "clip")
    with pytest.raises(ValueError, match="cannot cut the 128×168"):
        flow.cut_window(field[:206], tall)
    with pytest.raises(ValueError, match="resize mode takes the whole frame"):
        flow.FlowWindow("resize", 128, 64, below=40)
    with pytest.raises(ValueError, match="rows below the window"):
        flow.FlowWindow(below=-1)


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


@pytest.mark.parametrize("height, width, crop, margin", [(376, 1241, 224, 32), (376, 1241, 224, 100), (370, 1226, 224, 76), (201, 399, 96, 52), (200, 400, 96, 0), (120, 240, 96, 10_000)])
def test_flow_region_holds_the_centre_window(height, width, crop, margin):
    """docs/conventions.md §3: the region is the centre window grown by the margin, its edges
    moved outwards to multiples of 2^levels = 8 px of the frame, clipped to the frame."""
    window = flow.FlowWindow("crop", crop, crop, margin=margin)
    top, bottom, left, right = window.region(height, width)
    t, lft = (height - crop) // 2, (width - crop) // 2
    assert top <= max(0, t - margin) and left <= max(0, lft - margin)
    assert bottom >= min(height, t + crop + margin) and right >= min(width, lft + crop + margin)
    assert top % 8 == 0 and left % 8 == 0 and (bottom % 8 == 0 or bottom == height) and (right % 8 == 0 or right == width)
    assert top > max(0, t - margin) - 8 and left > max(0, lft - margin) - 8 and bottom < t + crop + margin + 8 and right < lft + crop + margin + 8
    assert flow.FlowWindow("resize", crop, 64, margin=margin).region(height, width) == (0, height, 0, width)
    assert window.region(height, width, flow.FarnebackParams(levels=2))[0] % 4 == 0
    with pytest.raises(ValueError, match="flow margin"):
        flow.FlowWindow(margin=-1)


@pytest.fixture(scope="module")
def rendered_pair(tmp_path_factory):
    """The first two of six rendered street frames (400×200): real parallax, up to ~4 px of flow.
    (The world is built around the whole drive: six frames give it more in the centre window
    than two, whose window moves 0.28 px on average.)"""
    from vocal_jax.data import kitti
    from vocal_jax.synth.dataset import synthesize

    root = tmp_path_factory.mktemp("rendered")
    synthesize(root, ["00"], frames=6, seed=0, size=(400, 200), progress=False, worlds="street")
    return tuple(kitti.read_image(p) for p in kitti.open_sequence(root, "00").images[:2])


def test_margin_flow_is_the_full_frame_flow_in_the_window(rendered_pair):
    """Farneback on the window + the default margin gives the window of the full-frame flow.

    The bound: benchmarks/flow_margin.py measured, on five rendered 1241×376 drives at a margin
    of 32, a mean difference of 1.1e-4 to 1.6e-3 of the mean |flow| (99 % of pixels within
    0.032 px, the worst 0.55 px); here (400×200, crop 96) it is about 1e-5 and 0.001 px at most.
    Asked: a mean under 1e-3 of the mean |flow| and every pixel within 0.05 px (the training
    noise σ, docs/conventions.md §3). Without the margin the window's flow is 0.1 of the mean
    |flow| off (up to ~3 px), which this refuses.
    """
    a, b = rendered_pair
    full = flow.cut_window(flow.farneback(a, b), flow.FlowWindow("crop", 96, 96))
    mag = np.linalg.norm(full, axis=-1).mean()
    assert mag > 0.3, "the pair must move"
    got = flow.pair_flow(a, b, flow.FlowWindow("crop", 96, 96))
    err = np.linalg.norm(got - full, axis=-1)
    assert err.mean() < 1e-3 * mag and err.max() < 0.05, (err.mean() / mag, err.max())
    bare = np.linalg.norm(flow.pair_flow(a, b, flow.FlowWindow("crop", 96, 96, margin=0)) - full, axis=-1)
    assert bare.mean() > 1e-2 * mag, "the margin must matter at this crop (else the test shows nothing)"
    # crop_resize cuts the same window, then resizes
    small = flow.FlowWindow("crop_resize", 96, 32)
    np.testing.assert_allclose(flow.pair_flow(a, b, small), flow.resize_flow(np.ascontiguousarray(got), 32, 32), atol=1e-6)
    # and so does a window reaching 40 rows below the square (to row 192 of 200)
    tall = flow.FlowWindow("crop", 96, 96, below=40)
    full_tall = flow.cut_window(flow.farneback(a, b), tall)
    err = np.linalg.norm(flow.pair_flow(a, b, tall) - full_tall, axis=-1)
    assert full_tall.shape == (136, 96, 2) and err.mean() < 1e-3 * mag and err.max() < 0.05, (err.mean() / mag, err.max())


def test_whole_frame_flow_where_the_window_needs_it(rendered_pair):
    """``resize`` mode, and a margin that covers the frame, run Farneback on the whole frame:
    bit for bit the full-frame flow, windowed."""
    a, b = rendered_pair
    full = flow.farneback(a, b)
    for window in (flow.FlowWindow("resize", 96, 48), flow.FlowWindow("resize", 96, 48, margin=0), flow.FlowWindow("crop", 96, 96, margin=400)):
        np.testing.assert_array_equal(flow.pair_flow(a, b, window), flow.cut_window(full, window), err_msg=str(window))


def test_equalised_frames_give_the_flow_of_faint_texture():
    """docs/conventions.md §3: Farneback with the paper's values reads a faint texture's motion
    far too short (OpenCV's solver damps where the image gradients are weak: real asphalt and
    dark foliage); the frames' contrast equalised first (CLAHE on the region the flow runs on),
    it reads the shift. The equalisation runs on the region, with tiles of a pixel size."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.normal(size=(200, 340)), (0, 0), 3)
    frame = np.clip(60 + 3 * texture / texture.std(), 0, 255)  # ±3 grey levels
    a, b = frame[:, 10:330].round().astype(np.uint8), frame[:, 7:327].round().astype(np.uint8)  # 3 px to the right
    plain, equalised = flow.FlowWindow("crop", 96, 96), flow.FlowWindow("crop", 96, 96, equalize=4.0)
    assert np.median(flow.pair_flow(a, b, plain)[..., 0]) < 1.0
    got = flow.pair_flow(a, b, equalised)
    assert abs(np.median(got[..., 0]) - 3.0) < 0.1 and abs(np.median(got[..., 1])) < 0.1
    # The same as equalising the region by hand, tiles of EQUALIZE_TILE px.
    top, bottom, left, right = equalised.region(*a.shape)
    region = [np.ascontiguousarray(f[top:bottom, left:right]) for f in (a, b)]
    grid = (-(-(right - left) // flow.EQUALIZE_TILE), -(-(bottom - top) // flow.EQUALIZE_TILE))
    clahe = cv2.createCLAHE(clipLimit=4.0, tileGridSize=grid)
    by_hand = flow.farneback(clahe.apply(region[0]), clahe.apply(region[1]))
    row, col = equalised.corner(*a.shape)
    np.testing.assert_array_equal(got, by_hand[row - top : row - top + 96, col - left : col - left + 96])
    with pytest.raises(ValueError, match="clip limit"):
        flow.FlowWindow(equalize=-1.0)


def test_farneback_at_half_resolution_reads_the_shift_in_source_pixels():
    """docs/conventions.md §3 (``FlowWindow.scale``): the frames shrunk by block means, Farneback on
    them, the field scaled and resized back: the same shift in pixels of the frames, at about a
    quarter of the work; odd frame sizes are padded to whole blocks and cut back."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.normal(size=(220, 360)), (0, 0), 2.5)
    frame = np.clip(128 + 40 * texture / texture.std(), 0, 255).round().astype(np.uint8)
    a, b = frame[10:211, 20:341], frame[8:209, 14:335]  # 201 × 321: 6 px right, 2 px down
    np.testing.assert_array_equal(flow.farneback_scaled(a, b, 1), flow.farneback(a, b))
    got = flow.farneback_scaled(a, b, 2)
    assert got.shape == (201, 321, 2) and got.dtype == np.float32
    inner = got[30:-30, 30:-30]
    assert abs(np.median(inner[..., 0]) - 6.0) < 0.15 and abs(np.median(inner[..., 1]) - 2.0) < 0.15
    # Through the window: the region is shrunk, not the window alone.
    window = flow.FlowWindow("crop_resize", 96, 32, scale=2)
    top, bottom, left, right = window.region(*a.shape)
    region = flow.farneback_scaled(np.ascontiguousarray(a[top:bottom, left:right]), np.ascontiguousarray(b[top:bottom, left:right]), 2)
    row, col = window.corner(*a.shape)
    expected = flow.resize_flow(np.ascontiguousarray(region[row - top : row - top + 96, col - left : col - left + 96]), 32, 32)
    np.testing.assert_array_equal(flow.pair_flow(a, b, window), expected)
    np.testing.assert_allclose(np.median(flow.pair_flow(a, b, window), axis=(0, 1)), [2.0, 2.0 / 3.0], atol=0.06)  # 96 → 32


@pytest.mark.parametrize("kwargs, message", [
    (dict(mode="crop", crop=96, size=96, scale=2), "the crop mode feeds the network full-resolution flow"),
    (dict(scale=0), "whole number ≥ 1"),
    (dict(scale=1.5), "whole number ≥ 1"),
    (dict(scale=True), "whole number ≥ 1"),
])
def test_a_flow_scale_that_is_not_a_whole_shrink_of_a_resized_window_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        flow.FlowWindow(**{"mode": "crop_resize", "crop": 96, "size": 32, **kwargs})
