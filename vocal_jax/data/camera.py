"""What a real camera adds to a rendered frame: exposure changes, vignetting, sensor noise.

The renderer draws ideal frames: the same gain in every frame, no lens falloff, no noise. Real
footage has all three, and each disturbs Farneback's brightness-constancy assumption in its
own way: a gain change between two frames looks like motion everywhere, vignetting makes the
brightness of a point depend on where it is in the image, noise blurs the fine texture. The
effects are applied to the rendered 8-bit frame, seeded per sequence, so a dataset is
reproducible; all of them off (the default) leaves the frames untouched.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# The exposure random walk stays within these gains (a camera's auto-exposure range).
GAIN_RANGE = (0.5, 2.0)


@dataclasses.dataclass(frozen=True)
class CameraEffects:
    """Per-frame photometric effects of a camera.

    Attributes:
      exposure: standard deviation of the frame-to-frame change of log gain (a random walk;
        0.05 ≈ 5 % per frame); the gain multiplies the frame.
      vignette: fraction of brightness lost in the image corners: the frame is multiplied by
        1 − vignette · (r / r_corner)², r the distance from the image centre.
      noise: standard deviation of additive Gaussian sensor noise, in grey levels.
    """

    exposure: float = 0.0
    vignette: float = 0.0
    noise: float = 0.0

    def __post_init__(self) -> None:
        if not (self.exposure >= 0 and 0 <= self.vignette < 1 and self.noise >= 0):
            raise ValueError(f"camera effects need exposure ≥ 0, 0 ≤ vignette < 1 and noise ≥ 0; got {self}")

    @property
    def enabled(self) -> bool:
        return bool(self.exposure or self.vignette or self.noise)


def gains(effects: CameraEffects, frames: int, rng: np.random.Generator) -> np.ndarray:
    """(frames,) exposure gains: a random walk of log gain from 1, kept within :data:`GAIN_RANGE`."""
    steps = rng.normal(scale=effects.exposure, size=frames) if effects.exposure else np.zeros(frames)
    steps[0] = 0.0
    return np.clip(np.exp(np.cumsum(steps)), *GAIN_RANGE)


def vignetting(effects: CameraEffects, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 brightness factor: 1 at the centre, 1 − vignette in the corners."""
    width, height = size
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    r2 = ((u - (width - 1) / 2) ** 2 + (v - (height - 1) / 2) ** 2) / (((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2)
    return (1.0 - effects.vignette * r2).astype(np.float32)


def apply(image: np.ndarray, *, gain: float, falloff: np.ndarray | None, noise: float, rng: np.random.Generator) -> np.ndarray:
    """One frame through the camera: gain, vignetting, noise, then 8-bit rounding.

    Args:
      image: (H, W) uint8 rendered frame.
      gain: this frame's exposure gain.
      falloff: :func:`vignetting`'s factor, or None.
      noise: sensor noise σ in grey levels.
      rng: the sequence's effect stream.

    Returns:
      (H, W) uint8.

    >>> frame = np.full((2, 3), 100, np.uint8)
    >>> apply(frame, gain=1.5, falloff=None, noise=0.0, rng=np.random.default_rng(0)).tolist()
    [[150, 150, 150], [150, 150, 150]]
    """
    out = image.astype(np.float32) * np.float32(gain)
    if falloff is not None:
        out *= falloff
    if noise:
        out += rng.normal(scale=noise, size=out.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
