"""Clipping and coverage: a window's coverage is the full frame's, cut; clipping keeps the part in front."""

from __future__ import annotations

import numpy as np
import pytest

from vocal_jax.synth import raster


def test_a_windows_coverage_is_the_full_frames_cut() -> None:
    """The mask of a polygon on a window equals the window's part of its full-frame mask,
    for polygons that cross the window's edges at sub-pixel positions."""
    rng = np.random.default_rng(3)
    k = np.array([[200.0, 0, 160.0], [0, 200.0, 60.0], [0, 0, 1]])
    size, window = (320, 120), (97, 31, 81, 47)
    for _ in range(30):
        centre = rng.uniform([-2.0, -1.0, 4.0], [2.0, 1.0, 8.0])
        u, v = rng.normal(size=(2, 3)) * [1.0, 1.0, 0.2]
        poly = [centre + a * u + b * v for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]  # a parallelogram
        full = raster.visible(poly, k, *size, raster.check_window(None, size))
        part = raster.visible(poly, k, *size, window)
        if part is None:
            continue
        uv, box, cut = full
        whole = raster.coverage(uv, box, cut)
        uv, box, cut = part
        u0, u1, v0, v1 = cut
        np.testing.assert_array_equal(raster.coverage(uv, box, cut), whole[v0 - full[2][2] : v1 - full[2][2], u0 - full[2][0] : u1 - full[2][0]])


def test_clip_keeps_the_part_in_front_of_the_plane() -> None:
    square = [np.array(p, float) for p in [[-1, 0, -1], [1, 0, -1], [1, 0, 3], [-1, 0, 3]]]
    front = raster.clip(square, 1.0, 1.0)
    assert min(p[2] for p in front) == pytest.approx(1.0) and max(p[2] for p in front) == pytest.approx(3.0)
    assert len(front) == 4
    assert raster.clip(square, 1.0, 5.0) == []


def test_depth_bands_cut_where_the_mip_level_is_whole() -> None:
    """A ground strip from 1 m to 20 m with unit 1 m: levels 0 … 4, bands cut at 2, 4, 8, 16 m."""
    strip = [np.array(p, float) for p in [[-1, 1, 1], [1, 1, 1], [1, 1, 20], [-1, 1, 20]]]
    bands = raster.depth_bands(strip, 1.0, 20.0, 1.0, 5)
    assert [n for _, n in bands] == [0, 1, 2, 3, 4]
    for piece, n in bands:
        zs = [p[2] for p in piece]
        assert min(zs) == pytest.approx(max(1.0, 2.0**n)) and max(zs) == pytest.approx(min(20.0, 2.0 ** (n + 1)))


def test_a_window_outside_the_frame_is_refused() -> None:
    assert raster.check_window(None, (160, 60)) == (0, 0, 160, 60)
    with pytest.raises(ValueError, match="does not lie in the 160×60 frame"):
        raster.check_window((150, 0, 20, 10), (160, 60))
