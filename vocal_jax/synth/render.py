"""A z-buffered rasteriser of textured planar polygons and a sky at infinity.

The synthetic sequences (:mod:`vocal_jax.synth.dataset`) are pictures of a fixed world of
planar convex polygons (a triangle repeats its last vertex, so every polygon has four) and a
sky box at infinity. Each polygon carries a texture map, a fixed affine function from world
points to texture metres, so a point of the world looks the same from every viewpoint: the
image motion is exactly the one that camera motion and scene depth induce.

A polygon is drawn on its clipped image bounding box: a ``cv2.fillConvexPoly`` mask, a
z-buffer of inverse depth, which is affine in the pixel coordinates on a plane, and texture
sampled by ``cv2.remap`` at the texel coordinates of the plane's image-to-texture homography,
evaluated per pixel from the pixel's own frame coordinates; polygons go front to back and
only the still-visible part of a box is textured. Polygons are clipped
against the near plane in 3-D first. Distant texture must not alias, so texture is filtered
trilinearly: the continuous mip level grows with log2 of the depth, each polygon is cut in
3-D where that level crosses an integer, and each piece blends its two levels per pixel. The
blur of a point thus changes smoothly with its distance, as a camera's pixel footprint does.

Every pixel is a function of its own frame coordinates only, so :func:`render` can draw a
``window`` of the frame, bit for bit the same pixels as the full frame's: the texture maps are
computed per pixel (``cv2.warpPerspective`` is not used, since its float32 arithmetic depends
on the output box's origin and width) and each mask is rasterised on the polygon's box clipped
to the full frame, whatever the window (the rasteriser's result depends on its clipping).

Conventions: poses are 4×4 world-from-camera ``T_w←c``, camera x right, y down, z forward;
pixel centres sit at integer coordinates (OpenCV's and KITTI's convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

NEAR = 0.25
"""Near clipping plane (m): nothing in the scenes comes this close to the camera."""
VIEW_RANGE = 200.0
"""Polygons whose nearest point is farther than this (m) are not drawn."""
MIP_ANISOTROPY = 0.5
"""How much a grazing view coarsens the mip level: footprint = (z/f) · |cos θ|^(−this)."""
MIP_BIAS = 0.0
"""Added to the continuous mip level log2(footprint / texel) (positive: blurrier)."""
SKY_EPS = 1e-3
"""Camera-frame z below which a sky-box direction counts as behind the camera."""
_SUBPIXEL_BITS = 4
"""Fixed-point fraction bits of the vertices given to ``cv2.fillConvexPoly``."""
_MAX_SIDE = 1 << 15
"""Largest frame side (px) :func:`render` accepts."""

SKY_FACES = np.array(
    [
        [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
        [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
        [[1, 0, 0], [0, 0, 1], [0, 1, 0]],
        [[1, 0, 0], [0, 0, -1], [0, -1, 0]],
        [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],
    ],
    dtype=np.float64,
)
"""(6, 3, 3) face frames of the sky box: row 2 is a face's outward axis in sky coordinates and
rows 0–1 its texture axes; texel (i, j) of an (M, M) face looks along
``[(2i + 1)/M − 1, (2j + 1)/M − 1, 1] · frame``."""
_SKY_CORNERS = np.array([[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float64)


@dataclass(frozen=True)
class Material:
    """A tileable texture and its mip pyramid.

    Attributes:
      levels: mip levels, level k of shape (N / 2^k, N / 2^k) uint8, each tiling the plane.
      texel: metres per texel at level 0; level k texels are ``texel · 2^k``.
    """

    levels: tuple[np.ndarray, ...]
    texel: float


@dataclass(frozen=True)
class Polygons:
    """A static scene: P textured planar polygons and a sky box; build it with :func:`make_polygons`.

    Attributes:
      vertices: (P, 4, 3) world vertices of convex polygons (triangles repeat a vertex).
      plane: (P, 4) unit normal n and offset d of each polygon's plane n·X = d; for a one-sided
        polygon n points to the side it is seen from.
      two_sided: (P,) bool, False where a polygon is invisible from behind (closed objects).
      plane_from_tex: (P, 3, 3) B with world point X = B · [s, t, 1] for texture metres (s, t).
      material: (P,) int index into ``materials``.
      gain: (P, 2) float32 brightness gain and offset applied to the texture values.
      materials: the textures.
      sky: six (M, M) uint8 sky-box faces (order of ``SKY_FACES``).
      sky_rotation: (3, 3) rotation taking world directions to sky-box directions.
      centroid: (P, 3) vertex means; radius: (P,) largest vertex distance from the centroid.
      tree: k-d tree over ``centroid``, for the range query of each frame.
    """

    vertices: np.ndarray
    plane: np.ndarray
    two_sided: np.ndarray
    plane_from_tex: np.ndarray
    material: np.ndarray
    gain: np.ndarray
    materials: tuple[Material, ...]
    sky: tuple[np.ndarray, ...]
    sky_rotation: np.ndarray
    centroid: np.ndarray
    radius: np.ndarray
    tree: cKDTree


def mip_pyramid(texture: np.ndarray, *, min_size: int = 8) -> tuple[np.ndarray, ...]:
    """Mip levels of a tileable texture, each low-passed and halved with wrap-around borders.

    Args:
      texture: (N, N) uint8 texture that tiles the plane; N a power of two.
      min_size: stop once a level is this small.

    Returns:
      levels, level k of shape (N / 2^k, N / 2^k) uint8, level 0 the input.

    >>> levels = mip_pyramid(np.zeros((64, 64), np.uint8))
    >>> [lv.shape[0] for lv in levels]
    [64, 32, 16, 8]
    """
    n = texture.shape[0]
    if texture.ndim != 2 or texture.shape[1] != n or n & (n - 1):
        raise ValueError(f"mip_pyramid needs a square power-of-two texture; got shape {texture.shape}")
    levels = [np.ascontiguousarray(texture, dtype=np.uint8)]
    pad = 4  # pyrDown's 5-tap kernel reads 2 texels beyond each edge
    while levels[-1].shape[0] > min_size:
        wrapped = cv2.copyMakeBorder(levels[-1], pad, pad, pad, pad, cv2.BORDER_WRAP)
        half = cv2.pyrDown(wrapped)
        levels.append(np.ascontiguousarray(half[pad // 2 : -pad // 2, pad // 2 : -pad // 2]))
    return tuple(levels)


def make_polygons(
    vertices: np.ndarray,
    tex_axes: np.ndarray,
    material: np.ndarray,
    materials: tuple[Material, ...],
    sky: tuple[np.ndarray, ...],
    *,
    two_sided: np.ndarray | None = None,
    gain: np.ndarray | None = None,
    sky_rotation: np.ndarray | None = None,
) -> Polygons:
    """Assemble a :class:`Polygons`: planes, texture maps and the range-query tree.

    Args:
      vertices: (P, 4, 3) convex planar polygons in world coordinates (a triangle repeats one
        vertex). The winding (right-hand rule) gives a one-sided polygon's visible side.
      tex_axes: (P, 2, 4) affine maps from world points to texture metres,
        ``(s, t) = tex_axes · [x, y, z, 1]``; must not be degenerate on the polygon's plane.
      material: (P,) int index into ``materials``.
      materials: the textures.
      sky: six (M, M) uint8 sky-box faces.
      two_sided: (P,) bool, default all True.
      gain: (P, 2) brightness gain and offset, default (1, 0).
      sky_rotation: (3, 3) world-to-sky rotation, default identity.

    Returns:
      The world.

    >>> quad = np.array([[[-1., 2, 5], [1, 2, 5], [1, 2, 7], [-1, 2, 7]]])
    >>> axes = np.array([[[1., 0, 0, 0], [0, 0, 1, 0]]])
    >>> tex = Material(mip_pyramid(np.full((16, 16), 200, np.uint8)), texel=0.1)
    >>> sky = tuple(np.zeros((8, 8), np.uint8) for _ in range(6))
    >>> make_polygons(quad, axes, np.array([0]), (tex,), sky).plane.round(3).tolist()
    [[0.0, -1.0, 0.0, -2.0]]
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    p = vertices.shape[0]
    if vertices.shape != (p, 4, 3):
        raise ValueError(f"vertices must have shape (P, 4, 3); got {vertices.shape}")
    if len(sky) != 6:
        raise ValueError(f"the sky box needs 6 faces; got {len(sky)}")
    tex_axes = np.asarray(tex_axes, dtype=np.float64).reshape(p, 2, 4)
    # Newell's normal: robust for quads and for triangles with a repeated vertex.
    nxt = np.roll(vertices, -1, axis=1)
    normal = np.cross(vertices, nxt).sum(axis=1)
    norm = np.linalg.norm(normal, axis=1)
    if np.any(norm < 1e-12):
        bad = int(np.flatnonzero(norm < 1e-12)[0])
        raise ValueError(f"polygon {bad} is degenerate (zero area): {vertices[bad].tolist()}")
    normal /= norm[:, None]
    centroid = vertices.mean(axis=1)
    offset = np.einsum("pi,pi->p", normal, centroid)
    # X = B [s, t, 1] solves [a_s; a_t; n] X = [s - o_s, t - o_t, d].
    system = np.concatenate([tex_axes[:, :, :3], normal[:, None, :]], axis=1)
    if np.any(np.abs(np.linalg.det(system)) < 1e-9):
        bad = int(np.flatnonzero(np.abs(np.linalg.det(system)) < 1e-9)[0])
        raise ValueError(f"polygon {bad}: its texture axes are degenerate on its plane")
    rhs = np.zeros((p, 3, 3))
    rhs[:, 0, 0] = rhs[:, 1, 1] = 1.0
    rhs[:, 0, 2] = -tex_axes[:, 0, 3]
    rhs[:, 1, 2] = -tex_axes[:, 1, 3]
    rhs[:, 2, 2] = offset
    plane_from_tex = np.linalg.solve(system, rhs)
    radius = np.linalg.norm(vertices - centroid[:, None], axis=2).max(axis=1)
    return Polygons(
        vertices=vertices,
        plane=np.concatenate([normal, offset[:, None]], axis=1),
        two_sided=np.ones(p, bool) if two_sided is None else np.asarray(two_sided, bool),
        plane_from_tex=plane_from_tex,
        material=np.asarray(material, dtype=np.int64),
        gain=np.tile([1.0, 0.0], (p, 1)).astype(np.float32) if gain is None else np.asarray(gain, np.float32),
        materials=tuple(materials),
        sky=tuple(np.ascontiguousarray(f, dtype=np.uint8) for f in sky),
        sky_rotation=np.eye(3) if sky_rotation is None else np.asarray(sky_rotation, np.float64),
        centroid=centroid,
        radius=radius,
        tree=cKDTree(centroid),
    )


def _clip(poly: list[np.ndarray], sign: float, limit: float) -> list[np.ndarray]:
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


def _depth_bands(poly: list[np.ndarray], zmin: float, zmax: float, unit: float, top: int) -> list[tuple[list[np.ndarray], int]]:
    """Cut a polygon (all z ≥ NEAR) where its continuous mip level log2(z / unit) is an integer.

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
        near_part = _clip(rest, -1.0, edge)
        if len(near_part) >= 3:
            pieces.append((near_part, n))
        rest = _clip(rest, 1.0, edge)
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


def _mask(uv: np.ndarray, box: tuple[int, int, int, int], cut: tuple[int, int, int, int]) -> np.ndarray:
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


def _texel_maps(h: np.ndarray, us: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` tables of a homography on a box: (len(vs), len(us)) float32 each.

    Args:
      h: (3, 3) homography from frame pixels to texels.
      us, vs: float64 frame coordinates of the box's columns and rows.

    Every entry is computed from its own pixel's (u, v) alone, in the same operations whatever
    the box, so a pixel's texel is the same in every box that holds it.
    """
    x = np.add.outer(h[0, 1] * vs + h[0, 2], h[0, 0] * us)
    y = np.add.outer(h[1, 1] * vs + h[1, 2], h[1, 0] * us)
    w = np.add.outer(h[2, 1] * vs + h[2, 2], h[2, 0] * us)
    np.divide(1.0, w, out=w)
    mx, my = np.empty(w.shape, np.float32), np.empty(w.shape, np.float32)
    np.multiply(x, w, out=mx, casting="same_kind")
    np.multiply(y, w, out=my, casting="same_kind")
    return mx, my


def _window_box(box: tuple[int, int, int, int], window: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
    """A frame box [u0, u1) × [v0, v1) cut to a window (left, top, width, height); None: disjoint."""
    u0, u1, v0, v1 = box
    left, top, width, height = window
    u0, u1, v0, v1 = max(u0, left), min(u1, left + width), max(v0, top), min(v1, top + height)
    return None if u1 <= u0 or v1 <= v0 else (u0, u1, v0, v1)


def _visible(poly: list[np.ndarray], k: np.ndarray, width: int, height: int, window: tuple[int, int, int, int]):
    """A clipped polygon's pixel vertices, frame box and the part of it inside ``window``, or
    None when it projects off the frame or outside the window."""
    projected = _project_box(poly, k, width, height)
    if projected is None:
        return None
    uv, box = projected
    cut = _window_box(box, window)
    return None if cut is None else (uv, box, cut)


def _draw_sky(world: Polygons, r_wc: np.ndarray, k: np.ndarray, size: tuple[int, int], window: tuple[int, int, int, int],
              image: np.ndarray, inv_depth: np.ndarray) -> None:
    """Fill the pixels no polygon covered with the sky box, seen only through the rotation.

    ``image`` and ``inv_depth`` are the ``window`` (left, top, width, height) of a frame of ``size``.
    """
    empty = inv_depth == 0.0
    rows = np.flatnonzero(empty.any(axis=1))
    if rows.size == 0:
        return
    width, height = size
    left, top = window[:2]
    # Only rows with empty pixels are sampled (the mask stays the full-frame box's: see _mask).
    reach = (left, top + int(rows[0]), window[2], int(rows[-1]) + 1 - int(rows[0]))
    sky_from_cam = world.sky_rotation @ r_wc
    k_inv = np.linalg.inv(k)
    for face, texture in zip(SKY_FACES, world.sky):
        m = texture.shape[0]
        dirs_cam = (_SKY_CORNERS @ face) @ sky_from_cam  # rows: R_cs · d_sky
        poly = _clip(list(dirs_cam), 1.0, SKY_EPS)
        if len(poly) < 3:
            continue
        seen = _visible(poly, k, width, height, reach)
        if seen is None:
            continue
        uv, box, cut = seen
        u0, u1, v0, v1 = cut
        lu, lv = u0 - left, v0 - top
        test = _mask(uv, box, cut) & empty[lv : lv + v1 - v0, lu : lu + u1 - u0]
        if not test.any():
            continue
        # Face coordinates (a, b) in [-1, 1] to texel centres.
        to_texel = np.array([[m / 2, 0, m / 2 - 0.5], [0, m / 2, m / 2 - 0.5], [0, 0, 1.0]])
        mx, my = _texel_maps(to_texel @ face @ sky_from_cam @ k_inv, np.arange(u0, u1, dtype=np.float64), np.arange(v0, v1, dtype=np.float64))
        warped = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        np.copyto(image[lv : lv + v1 - v0, lu : lu + u1 - u0], warped, where=test)


def render(
    world: Polygons,
    pose: np.ndarray,
    k: np.ndarray,
    size: tuple[int, int],
    *,
    window: tuple[int, int, int, int] | None = None,
    view_range: float = VIEW_RANGE,
    sky: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one frame of a world, or a window of it.

    Args:
      world: the scene (:func:`make_polygons`).
      pose: (4, 4) world-from-camera ``T_w←c``.
      k: (3, 3) camera intrinsics of the full frame.
      size: (width, height) of the full frame in pixels.
      window: (left, top, width, height) of the frame to draw, or None for all of it; the
        result is bit for bit ``render(...)[top : top + height, left : left + width]``.
      view_range: polygons farther than this (m) are skipped.
      sky: draw the sky box where no polygon is (False: leave those pixels 0, for a layer of
        moving objects laid over another render by depth).

    Returns:
      image (h, w) uint8 and depth (h, w) float32 of the window (default: the frame):
      camera-frame z in metres, inf on the sky.

    >>> quad = np.array([[[-50., 1.65, 1], [50, 1.65, 1], [50, 1.65, 60], [-50, 1.65, 60]]])
    >>> axes = np.array([[[1., 0, 0, 0], [0, 0, 1, 0]]])
    >>> tex = Material(mip_pyramid(np.full((16, 16), 200, np.uint8)), texel=0.1)
    >>> sky = tuple(np.full((8, 8), 50, np.uint8) for _ in range(6))
    >>> w = make_polygons(quad, axes, np.array([0]), (tex,), sky, two_sided=np.array([False]))
    >>> k = np.array([[100.0, 0, 80], [0, 100, 30], [0, 0, 1]])
    >>> img, depth = render(w, np.eye(4), k, (160, 60))
    >>> int(img[59, 80]), int(img[0, 80]), round(float(depth[59, 80]), 3)
    (200, 50, 5.69)
    >>> bool((render(w, np.eye(4), k, (160, 60), window=(70, 20, 30, 40))[0] == img[20:60, 70:100]).all())
    True
    """
    width, height = size
    pose = np.asarray(pose, dtype=np.float64)
    k = np.asarray(k, dtype=np.float64)
    if pose.shape != (4, 4) or k.shape != (3, 3):
        raise ValueError(f"render needs a (4, 4) pose and (3, 3) intrinsics; got {pose.shape} and {k.shape}")
    if width <= 0 or height <= 0 or width > _MAX_SIDE or height > _MAX_SIDE:
        raise ValueError(f"image size must be positive (width, height), each side at most {_MAX_SIDE}; got {size}")
    window = check_window(window, size)
    r_wc, centre = pose[:3, :3], pose[:3, 3]
    image = np.zeros((window[3], window[2]), np.uint8)
    inv_depth = np.zeros((window[3], window[2]), np.float32)

    reach = view_range + (float(world.radius.max()) if len(world.radius) else 0.0)
    cand = np.asarray(world.tree.query_ball_point(centre, reach), dtype=np.int64)
    if cand.size:
        cand = cand[np.linalg.norm(world.centroid[cand] - centre, axis=1) - world.radius[cand] < view_range]
    if cand.size:
        _draw_polygons(world, cand, r_wc, centre, k, (width, height), window, image, inv_depth)
    if sky:
        _draw_sky(world, r_wc, k, (width, height), window, image, inv_depth)
    with np.errstate(divide="ignore"):
        depth = np.where(inv_depth > 0.0, 1.0 / inv_depth, np.inf).astype(np.float32)
    return image, depth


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


# A polygon whose every vertex lies this far (px) beyond a window's edge cannot reach the window
# (the rasteriser rounds vertices to 1/16 px; its spans to the nearest pixel).
_CULL_SLACK = 4.0


def _draw_polygons(
    world: Polygons,
    cand: np.ndarray,
    r_wc: np.ndarray,
    centre: np.ndarray,
    k: np.ndarray,
    size: tuple[int, int],
    window: tuple[int, int, int, int],
    image: np.ndarray,
    inv_depth: np.ndarray,
) -> None:
    """Cull, clip, band and draw the candidate polygons ``cand`` front to back.

    ``image`` and ``inv_depth`` are the ``window`` of a frame of ``size``. Everything up to the
    drawing loop is the full frame's, whatever the window; the window only skips polygons.
    """
    width, height = size
    left, top, win_w, win_h = window
    fx, cx, fy, cy = k[0, 0], k[0, 2], k[1, 1], k[1, 2]
    cam = (world.vertices[cand] - centre) @ r_wc  # (n, 4, 3): R_cw (X - c)
    x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
    outside = (
        np.all(z < NEAR, axis=1)
        | np.all(fx * x + cx * z < 0, axis=1)
        | np.all(fx * x + (cx - width) * z > 0, axis=1)
        | np.all(fy * y + cy * z < 0, axis=1)
        | np.all(fy * y + (cy - height) * z > 0, axis=1)
    )
    plane = world.plane[cand]
    side = plane[:, :3] @ centre - plane[:, 3]  # > 0: the camera is on the normal's side
    outside |= ~world.two_sided[cand] & (side <= 0.0)
    keep = np.flatnonzero(~outside)
    if keep.size == 0:
        return
    cam, plane, side, cand = cam[keep], plane[keep], side[keep], cand[keep]
    zmin_all = np.maximum(cam[..., 2].min(axis=1), NEAR)
    order = np.argsort(zmin_all, kind="stable")
    if window != (0, 0, width, height):
        # Polygons wholly beyond an edge of the window (by a margin) draw nothing in it.
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        s = _CULL_SLACK
        away = (
            np.all(fx * x + (cx - (left - s)) * z < 0, axis=1)
            | np.all(fx * x + (cx - (left + win_w + s)) * z > 0, axis=1)
            | np.all(fy * y + (cy - (top - s)) * z < 0, axis=1)
            | np.all(fy * y + (cy - (top + win_h + s)) * z > 0, axis=1)
        )
        order = order[~away[order]]

    r_cw = r_wc.T
    t_cw = -r_cw @ centre
    # G maps texture metres to image pixels: K (R_cw B + t_cw e3ᵀ).
    b = world.plane_from_tex[cand]
    g = np.einsum("ij,pjk->pik", k @ r_cw, b)
    g[:, :, 2] += k @ t_cw
    tex_from_img = np.linalg.inv(g)
    # Inverse depth on the plane: 1/z = (K^-T n_c) · [u, v, 1] / d_c with d_c = -side.
    n_cam = plane[:, :3] @ r_wc
    coef = (n_cam @ np.linalg.inv(k)) / (-side)[:, None]
    # Cosine between each polygon's normal and the ray to it, for the anisotropy of mip choice.
    centre_cam = cam.mean(axis=1)
    cos_view = np.abs(np.einsum("pi,pi->p", n_cam, centre_cam)) / np.maximum(np.linalg.norm(centre_cam, axis=1), 1e-9)
    cos_view = np.maximum(cos_view, 1e-3)
    # Frame coordinates of the window's columns and rows (every per-pixel value is computed from these).
    us = np.arange(left, left + win_w, dtype=np.float32)
    vs = np.arange(top, top + win_h, dtype=np.float32)
    us64, vs64 = us.astype(np.float64), vs.astype(np.float64)
    f_mean = 0.5 * (fx + fy)

    for i in order:
        poly = list(cam[i])
        zs = cam[i, :, 2]
        if zs.min() < NEAR:
            poly = _clip(poly, 1.0, NEAR)
            if len(poly) < 3:
                continue
            zs = np.array([p[2] for p in poly])
        mat = world.materials[world.material[cand[i]]]
        alpha, beta = world.gain[cand[i]]
        # The continuous mip level is log2(z / unit); texel footprint = z / f · |cos θ|^-a.
        unit = mat.texel * f_mean * cos_view[i] ** MIP_ANISOTROPY * 2.0**-MIP_BIAS
        cu, cv, cw = (float(c) for c in coef[i])
        shift = None  # _texel_shift, once the polygon shows
        for piece, n in _depth_bands(poly, float(zs.min()), float(zs.max()), unit, len(mat.levels) - 1):
            seen = _visible(piece, k, width, height, window)
            if seen is None:
                continue
            uv, box, cut = seen
            u0, u1, v0, v1 = cut
            lu0, lu1, lv0, lv1 = u0 - left, u1 - left, v0 - top, v1 - top
            inv_z = (cu * us[lu0:lu1])[None, :] + (cv * vs[lv0:lv1] + cw)[:, None]
            zbuf = inv_depth[lv0:lv1, lu0:lu1]
            test = _mask(uv, box, cut) & (inv_z > zbuf)
            # Texture only the part of the box that is visible (occluded parts cost nothing).
            c0, r0, bw, bh = cv2.boundingRect(test.view(np.uint8))
            if bw == 0:
                continue
            r1, c1 = r0 + bh, c0 + bw
            test, inv_z, zbuf = test[r0:r1, c0:c1], inv_z[r0:r1, c0:c1], zbuf[r0:r1, c0:c1]
            if shift is None:
                shift = _texel_shift(mat, tex_from_img[i], k @ poly[0])
            texels = _sample(mat, n, tex_from_img[i], shift, us64[lu0 + c0 : lu0 + c1], vs64[lv0 + r0 : lv0 + r1], inv_z, unit)
            if alpha != 1.0 or beta != 0.0:
                texels = cv2.convertScaleAbs(texels, alpha=float(alpha), beta=float(beta))
            np.copyto(image[lv0 + r0 : lv0 + r1, lu0 + c0 : lu0 + c1], texels, where=test)
            np.copyto(zbuf, inv_z, where=test)


def _texel_shift(mat: Material, tex_from_img: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """Whole texture periods (s, t) to take off a polygon's texel coordinates.

    The texture tiles, so moving the texel of the homogeneous pixel ``anchor`` (a point of the
    polygon) near the origin changes nothing but precision: the float32 remap tables keep it
    however far the polygon lies from the world's origin.
    """
    st = tex_from_img @ anchor
    return np.floor(st[:2] / st[2] / (mat.levels[0].shape[0] * mat.texel))


def _level_homography(mat: Material, level: int, tex_from_img: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The homography from frame pixels to the texels of mip ``level``, less ``shift`` periods."""
    n_level = mat.levels[level].shape[0]
    scale = 1.0 / (mat.texel * 2.0**level)
    h = tex_from_img * np.array([[scale], [scale], [1.0]])
    h[:2] -= (shift * n_level)[:, None] * h[2]
    return h


def _sample(mat: Material, n: int, tex_from_img: np.ndarray, shift: np.ndarray, us: np.ndarray, vs: np.ndarray, inv_z: np.ndarray, unit: float) -> np.ndarray:
    """Texture values on a pixel box, blended between mip levels n and n + 1 by depth (trilinear).

    Args:
      mat: the material.
      n: the piece's lower mip level (its continuous level lies in [n, n + 1]).
      tex_from_img: (3, 3) homography from frame pixels to texture metres.
      shift: :func:`_texel_shift` of the polygon.
      us, vs: float64 frame coordinates of the box's columns and rows.
      inv_z: (bh, bw) inverse depth on the box.
      unit: depth (m) at which the continuous level is 0.

    Returns:
      (bh, bw) uint8.
    """
    top = len(mat.levels) - 1
    level = min(max(n, 0), top)
    mx, my = _texel_maps(_level_homography(mat, level, tex_from_img, shift), us, vs)
    near = cv2.remap(mat.levels[level], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    if n < 0 or n >= top:
        return near
    # Level n + 1's homography is level n's with its first two rows halved, exactly (its scale
    # and texture size are halved, both powers of two), so its tables are these halved: the
    # same floats :func:`_texel_maps` would give, at a fraction of the cost.
    np.multiply(mx, np.float32(0.5), out=mx)
    np.multiply(my, np.float32(0.5), out=my)
    far = cv2.remap(mat.levels[n + 1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    # Blend weight: the fractional level log2(z / unit) − n, z = 1 / inv_z.
    t = np.clip(-np.log2(np.maximum(inv_z, np.float32(1e-12)) * np.float32(unit)) - np.float32(n), 0.0, 1.0)
    return cv2.blendLinear(near, far, 1.0 - t, t)
