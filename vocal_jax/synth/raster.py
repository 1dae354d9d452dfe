"""Polygons on a window of a frame: clipping in 3-D, projection and pixel coverage.

The rasteriser (:mod:`vocal_jax.synth.render`) draws a convex camera-frame polygon by clipping
it against planes of constant depth (:func:`clip`, :func:`depth_bands`), projecting it and
taking the pixels it covers (:func:`visible`, :func:`coverage`). A window of the frame must get
the very pixels the full frame gets there, so a polygon's coverage is always rasterised on its
box clipped to the full frame, then cut to the window.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_SUBPIXEL_BITS = 4
"""Fixed-point fraction bits of the vertices given to ``cv2.fillConvexPoly``."""

# A polygon whose every vertex lies this far (px) beyond a window's edge cannot reach the window
# (the rasteriser rounds vertices to 1/16 px; its spans to the nearest pixel).
CULL_SLACK = 4.0


def clip(poly: list[np.ndarray], sign: float, limit: float) -> list[np.ndarray]:
    """Sutherland–Hodgman clip of a camera-frame polygon to the half-space sign·(z − limit) ≥ 0."""
    out: list[np.ndarray] = []
    m = len(poly)
    for i in range(m):
        p, q = poly[i], poly[(i + 1) % m]
        dp, dq = sign * (p[2] - limit), sign * (q[2] - limit)
        if dp >= 0.0:
            out.append(p)
        if (dp >= 0.0) != (dq >= 0.0):
            out.append(p + (q - p) * (dp / (dp - dq)))
    return out


def depth_bands(poly: list[np.ndarray], zmin: float, zmax: float, unit: float, top: int) -> list[tuple[list[np.ndarray], int]]:
    """Cut a polygon (clipped to the near plane already) where its continuous mip level log2(z / unit) is an integer.

    Returns:
      (piece, n) pairs: within a piece the level lies in [n, n + 1]; n = -1 gathers all depths
      below level 0 and n = ``top`` all beyond the coarsest level.
    """
    lo = max(int(np.floor(np.log2(zmin / unit))), -1)
    hi = min(int(np.floor(np.log2(zmax / unit))), top)
    pieces = []
    rest = poly
    for n in range(lo, hi):
        edge = unit * 2.0 ** (n + 1)
        near_part = clip(rest, -1.0, edge)
        if len(near_part) >= 3:
            pieces.append((near_part, n))
        rest = clip(rest, 1.0, edge)
        if len(rest) < 3:
            return pieces
    pieces.append((rest, hi))
    return pieces


def _bbox(uv: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Integer pixel box [u0, u1) × [v0, v1) of projected vertices, clipped to the image."""
    (umin, vmin), (umax, vmax) = uv.min(axis=0).tolist(), uv.max(axis=0).tolist()
    u0, u1 = max(math.floor(umin), 0), min(math.ceil(umax) + 1, width)
    v0, v1 = max(math.floor(vmin), 0), min(math.ceil(vmax) + 1, height)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, u1, v0, v1


def _project_box(poly: list[np.ndarray], k: np.ndarray, width: int, height: int) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """Camera-frame vertices (z > 0) → their pixel coordinates and :func:`_bbox` (None: off-image)."""
    pts = np.array(poly)
    uv = (pts @ k.T)[:, :2] / pts[:, 2:3]
    box = _bbox(uv, width, height)
    return None if box is None else (uv, box)


def coverage(uv: np.ndarray, box: tuple[int, int, int, int], cut: tuple[int, int, int, int]) -> np.ndarray:
    """Boolean coverage of a convex polygon with frame vertices ``uv`` on ``cut``, a part of its box.

    The polygon is rasterised on its whole ``box`` (:func:`_bbox`, clipped to the full frame),
    then cut: ``cv2.fillConvexPoly``'s pixels depend on where the image clips the polygon, so
    a window's mask is the full frame's only when both are drawn on the same box.
    """
    u0, u1, v0, v1 = box
    mask = np.zeros((v1 - v0, u1 - u0), np.uint8)
    pts = np.round((uv - (u0, v0)) * (1 << _SUBPIXEL_BITS)).astype(np.int32)
    cv2.fillConvexPoly(mask, pts, 1, cv2.LINE_8, _SUBPIXEL_BITS)
    cu0, cu1, cv0, cv1 = cut
    return mask[cv0 - v0 : cv1 - v0, cu0 - u0 : cu1 - u0].view(bool)


def _window_box(box: tuple[int, int, int, int], window: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
    """A frame box [u0, u1) × [v0, v1) cut to a window (left, top, width, height); None: disjoint."""
    u0, u1, v0, v1 = box
    left, top, width, height = window
    u0, u1, v0, v1 = max(u0, left), min(u1, left + width), max(v0, top), min(v1, top + height)
    return None if u1 <= u0 or v1 <= v0 else (u0, u1, v0, v1)


def visible(poly: list[np.ndarray], k: np.ndarray, width: int, height: int, window: tuple[int, int, int, int]):
    """A clipped polygon's pixel vertices, frame box and the part of it inside ``window``, or
    None when it projects off the frame or outside the window."""
    projected = _project_box(poly, k, width, height)
    if projected is None:
        return None
    uv, box = projected
    cut = _window_box(box, window)
    return None if cut is None else (uv, box, cut)


def check_window(window: tuple[int, int, int, int] | None, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """A window (left, top, width, height) as four ints, checked to lie in a frame of ``size``;
    None: the whole frame.

    >>> check_window(None, (160, 60))
    (0, 0, 160, 60)
    """
    width, height = size
    if window is None:
        return 0, 0, width, height
    left, top, w, h = (int(v) for v in window)
    if w <= 0 or h <= 0 or left < 0 or top < 0 or left + w > width or top + h > height:
        raise ValueError(f"window (left, top, width, height) = {tuple(window)} does not lie in the {width}×{height} frame")
    return left, top, w, h
