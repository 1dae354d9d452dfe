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
pixel centres sit at integer coordinates (OpenCV's and KITTI's convention). Materials and
their sampling are :mod:`vocal_jax.synth.texture`'s; clipping and pixel coverage are
:mod:`vocal_jax.synth.raster`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vocal_jax.synth import raster, texture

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
    materials: tuple[texture.Material, ...]
    sky: tuple[np.ndarray, ...]
    sky_rotation: np.ndarray
    centroid: np.ndarray
    radius: np.ndarray
    tree: cKDTree




def make_polygons(
    vertices: np.ndarray,
    tex_axes: np.ndarray,
    material: np.ndarray,
    materials: tuple[texture.Material, ...],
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
    >>> tex = texture.Material(texture.mip_pyramid(np.full((16, 16), 200, np.uint8)), texel=0.1)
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
    # Only rows with empty pixels are sampled (the mask stays the full-frame box's: see raster.coverage).
    reach = (left, top + int(rows[0]), window[2], int(rows[-1]) + 1 - int(rows[0]))
    sky_from_cam = world.sky_rotation @ r_wc
    k_inv = np.linalg.inv(k)
    for face, face_texels in zip(SKY_FACES, world.sky):
        m = face_texels.shape[0]
        dirs_cam = (_SKY_CORNERS @ face) @ sky_from_cam  # rows: R_cs · d_sky
        poly = raster.clip(list(dirs_cam), 1.0, SKY_EPS)
        if len(poly) < 3:
            continue
        seen = raster.visible(poly, k, width, height, reach)
        if seen is None:
            continue
        uv, box, cut = seen
        u0, u1, v0, v1 = cut
        lu, lv = u0 - left, v0 - top
        test = raster.coverage(uv, box, cut) & empty[lv : lv + v1 - v0, lu : lu + u1 - u0]
        if not test.any():
            continue
        # Face coordinates (a, b) in [-1, 1] to texel centres.
        to_texel = np.array([[m / 2, 0, m / 2 - 0.5], [0, m / 2, m / 2 - 0.5], [0, 0, 1.0]])
        mx, my = texture.texel_maps(to_texel @ face @ sky_from_cam @ k_inv, np.arange(u0, u1, dtype=np.float64), np.arange(v0, v1, dtype=np.float64))
        warped = cv2.remap(face_texels, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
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
    >>> tex = texture.Material(texture.mip_pyramid(np.full((16, 16), 200, np.uint8)), texel=0.1)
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
    window = raster.check_window(window, size)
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
        s = raster.CULL_SLACK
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
            poly = raster.clip(poly, 1.0, NEAR)
            if len(poly) < 3:
                continue
            zs = np.array([p[2] for p in poly])
        mat = world.materials[world.material[cand[i]]]
        alpha, beta = world.gain[cand[i]]
        # The continuous mip level is log2(z / unit); texel footprint = z / f · |cos θ|^-a.
        unit = mat.texel * f_mean * cos_view[i] ** MIP_ANISOTROPY * 2.0**-MIP_BIAS
        cu, cv, cw = (float(c) for c in coef[i])
        shift = None  # texture.texel_shift, once the polygon shows
        for piece, n in raster.depth_bands(poly, float(zs.min()), float(zs.max()), unit, len(mat.levels) - 1):
            seen = raster.visible(piece, k, width, height, window)
            if seen is None:
                continue
            uv, box, cut = seen
            u0, u1, v0, v1 = cut
            lu0, lu1, lv0, lv1 = u0 - left, u1 - left, v0 - top, v1 - top
            inv_z = (cu * us[lu0:lu1])[None, :] + (cv * vs[lv0:lv1] + cw)[:, None]
            zbuf = inv_depth[lv0:lv1, lu0:lu1]
            test = raster.coverage(uv, box, cut) & (inv_z > zbuf)
            # Texture only the part of the box that is visible (occluded parts cost nothing).
            c0, r0, bw, bh = cv2.boundingRect(test.view(np.uint8))
            if bw == 0:
                continue
            r1, c1 = r0 + bh, c0 + bw
            test, inv_z, zbuf = test[r0:r1, c0:c1], inv_z[r0:r1, c0:c1], zbuf[r0:r1, c0:c1]
            if shift is None:
                shift = texture.texel_shift(mat, tex_from_img[i], k @ poly[0])
            texels = texture.sample(mat, n, tex_from_img[i], shift, us64[lu0 + c0 : lu0 + c1], vs64[lv0 + r0 : lv0 + r1], inv_z, unit)
            if alpha != 1.0 or beta != 0.0:
                texels = cv2.convertScaleAbs(texels, alpha=float(alpha), beta=float(beta))
            np.copyto(image[lv0 + r0 : lv0 + r1, lu0 + c0 : lu0 + c1], texels, where=test)
            np.copyto(zbuf, inv_z, where=test)
