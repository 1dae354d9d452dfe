"""Materials: mip pyramids that tile, and the remap tables their sampling uses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from vocal_jax.synth import texture


def noise_material(seed: int, *, n: int = 256, texel: float = 0.02, mips: bool = True) -> texture.Material:
    rng = np.random.default_rng(seed)
    tex = ndimage.gaussian_filter(rng.uniform(0, 255, (n, n)), 1.5, mode="wrap")
    tex = np.clip((tex - tex.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    levels = texture.mip_pyramid(tex) if mips else (tex,)
    return texture.Material(levels, texel=texel)


def test_mip_pyramid_is_shift_equivariant_with_wrap() -> None:
    """Rolling the texture by 2^k texels rolls level k by one texel: the borders wrap."""
    tex = noise_material(1).levels[0]
    levels = texture.mip_pyramid(tex)
    rolled = texture.mip_pyramid(np.roll(tex, (8, -16), axis=(0, 1)))
    assert [lv.shape[0] for lv in levels] == [256, 128, 64, 32, 16, 8]
    for k in range(4):
        np.testing.assert_array_equal(rolled[k], np.roll(levels[k], (8 >> k, -16 >> k), axis=(0, 1)))
        assert abs(float(levels[k].mean()) - float(tex.mean())) < 1.0


def test_mip_pyramid_rejects_non_square() -> None:
    with pytest.raises(ValueError, match="power-of-two"):
        texture.mip_pyramid(np.zeros((64, 32), np.uint8))


def test_the_next_mip_levels_tables_are_this_levels_halved_bit_for_bit() -> None:
    """:func:`texture.sample` takes level n + 1's remap tables as level n's × 0.5 instead of computing them:
    the homography's first two rows halve exactly (its scale and the texture size are powers of
    two), so the shortcut must give the very floats :func:`texture.texel_maps` computes."""
    rng = np.random.default_rng(5)
    mat = noise_material(1, n=256, texel=0.03)
    us, vs = np.arange(400, 700, dtype=np.float64), np.arange(150, 370, dtype=np.float64)
    for _ in range(20):
        tex_from_img = rng.normal(size=(3, 3)) * [[0.01], [0.01], [0.001]] + [[0, 0, 3.0], [0, 0, -2.0], [0, 0, 1.0]]
        shift = texture.texel_shift(mat, tex_from_img, np.array([550.0, 250.0, 1.0]))
        for n in range(len(mat.levels) - 1):
            mx, my = texture.texel_maps(texture.level_homography(mat, n, tex_from_img, shift), us, vs)
            nx, ny = texture.texel_maps(texture.level_homography(mat, n + 1, tex_from_img, shift), us, vs)
            assert np.array_equal(mx * np.float32(0.5), nx) and np.array_equal(my * np.float32(0.5), ny)
