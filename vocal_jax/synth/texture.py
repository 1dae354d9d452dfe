"""Textures on planes: tileable maps, their mip pyramids and trilinear sampling.

A material is a tileable texture with a mip pyramid (:func:`mip_pyramid`). The rasteriser
(:mod:`vocal_jax.synth.render`) samples it on a pixel box through the homography from frame
pixels to texture metres: :func:`texel_maps` gives ``cv2.remap`` tables computed from each
pixel's own frame coordinates (so a window of a frame samples the same texels as the frame),
and :func:`sample` blends the two mip levels around the continuous level log2(z / unit) that a
pixel's depth gives, as a camera's pixel footprint grows with distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Material:
    """A tileable texture and its mip pyramid.

    Attributes:
      levels: mip levels, level k of shape (N / 2^k, N / 2^k) uint8, each tiling the plane.
      texel: metres per texel at level 0; level k texels are ``texel · 2^k``.
    """

    levels: tuple[np.ndarray, ...]
    texel: float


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


def texel_maps(h: np.ndarray, us: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def texel_shift(mat: Material, tex_from_img: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """Whole texture periods (s, t) to take off a polygon's texel coordinates.

    The texture tiles, so moving the texel of the homogeneous pixel ``anchor`` (a point of the
    polygon) near the origin changes nothing but precision: the float32 remap tables keep it
    however far the polygon lies from the world's origin.
    """
    st = tex_from_img @ anchor
    return np.floor(st[:2] / st[2] / (mat.levels[0].shape[0] * mat.texel))


def level_homography(mat: Material, level: int, tex_from_img: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The homography from frame pixels to the texels of mip ``level``, less ``shift`` periods."""
    n_level = mat.levels[level].shape[0]
    scale = 1.0 / (mat.texel * 2.0**level)
    h = tex_from_img * np.array([[scale], [scale], [1.0]])
    h[:2] -= (shift * n_level)[:, None] * h[2]
    return h


def sample(mat: Material, n: int, tex_from_img: np.ndarray, shift: np.ndarray, us: np.ndarray, vs: np.ndarray, inv_z: np.ndarray, unit: float) -> np.ndarray:
    """Texture values on a pixel box, blended between mip levels n and n + 1 by depth (trilinear).

    Args:
      mat: the material.
      n: the piece's lower mip level (its continuous level lies in [n, n + 1]).
      tex_from_img: (3, 3) homography from frame pixels to texture metres.
      shift: :func:`texel_shift` of the polygon.
      us, vs: float64 frame coordinates of the box's columns and rows.
      inv_z: (bh, bw) inverse depth on the box.
      unit: depth (m) at which the continuous level is 0.

    Returns:
      (bh, bw) uint8.
    """
    top = len(mat.levels) - 1
    level = min(max(n, 0), top)
    mx, my = texel_maps(level_homography(mat, level, tex_from_img, shift), us, vs)
    near = cv2.remap(mat.levels[level], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    if n < 0 or n >= top:
        return near
    # Level n + 1's homography is level n's with its first two rows halved, exactly (its scale
    # and texture size are halved, both powers of two), so its tables are these halved: the
    # same floats :func:`texel_maps` would give, at a fraction of the cost.
    np.multiply(mx, np.float32(0.5), out=mx)
    np.multiply(my, np.float32(0.5), out=my)
    far = cv2.remap(mat.levels[n + 1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    # Blend weight: the fractional level log2(z / unit) − n, z = 1 / inv_z.
    t = np.clip(-np.log2(np.maximum(inv_z, np.float32(1e-12)) * np.float32(unit)) - np.float32(n), 0.0, 1.0)
    return cv2.blendLinear(near, far, 1.0 - t, t)
