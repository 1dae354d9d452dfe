"""What a real camera adds to a rendered frame: exposure, vignetting, noise, motion blur, a lens.

The renderer draws ideal frames: the same gain in every frame, no lens falloff, no noise, an
instantaneous shutter and a pinhole. Real footage has all of these, and each disturbs
Farneback's brightness-constancy assumption in its own way: a gain change between two frames
looks like motion everywhere, vignetting makes the brightness of a point depend on where it is
in the image, noise blurs the fine texture, a shutter open while the car moves smears near
things along their flow, and a real lens bends straight lines (KITTI's frames are rectified,
which undoes the bend but resamples the image twice). The effects are seeded per sequence, so
a dataset is reproducible; all of them off (the default) leaves the frames untouched.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from vocal_jax import geometry

# The exposure random walk stays within these gains (a camera's auto-exposure range).
GAIN_RANGE = (0.5, 2.0)
AUTO_EXPOSURE_TAU = 2.0
"""Time constant (s) with which auto-exposure pulls the gain back to 1 (a free random walk
drifts until the frames saturate)."""
AUTO_EXPOSURE_RHO = math.exp(-0.1 / AUTO_EXPOSURE_TAU)
MAX_SHUTTER = 0.05
"""Longest exposure time (s): half the frame interval at 10 Hz."""
SHUTTER_STEP = 0.005
"""One render per this much exposure time (s). Every render costs a whole frame (the
countryside's 10 ms shutter at 2.5 ms made its test drive 41 % of the default's rendering); at
5 ms the ghosts of the fastest road pixels (~40 px/frame at the frame's bottom) stay 2 px apart,
finer than Farneback's 5-px polynomial neighbourhood."""


@dataclasses.dataclass(frozen=True)
class CameraEffects:
    """Per-frame photometric effects of a camera.

    Attributes:
      exposure: standard deviation of the frame-to-frame change of log gain (0.05 ≈ 5 % per
        frame), pulled back to 1 by auto-exposure (:func:`gains`); the gain multiplies the frame.
      vignette: fraction of brightness lost in the image corners: the frame is multiplied by
        1 − vignette · (r / r_corner)², r the distance from the image centre.
      noise: standard deviation of additive Gaussian sensor noise, in grey levels.
      shutter: exposure time (s), centred on the frame's pose: the frame is the mean of
        :func:`shutter_samples` renders along the motion (0: instantaneous).
      distortion: radial lens coefficients (k1, k2) of OpenCV's model; the frame is distorted
        by that lens, then rectified with the same K (as KITTI's frames are), so only the
        resampling remains (0, 0: a pinhole).
    """

    exposure: float = 0.0
    vignette: float = 0.0
    noise: float = 0.0
    shutter: float = 0.0
    distortion: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.exposure >= 0 and 0 <= self.vignette < 1 and self.noise >= 0 and 0 <= self.shutter <= MAX_SHUTTER):
            raise ValueError(f"camera effects need exposure ≥ 0, 0 ≤ vignette < 1, noise ≥ 0 and 0 ≤ shutter ≤ {MAX_SHUTTER} s; got {self}")
        if len(self.distortion) != 2 or not all(abs(c) <= 1.0 for c in self.distortion):
            raise ValueError(f"lens distortion is (k1, k2), each within ±1; got {self.distortion}")
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))

    @property
    def photometric(self) -> bool:
        """Whether :func:`apply` changes a frame."""
        return bool(self.exposure or self.vignette or self.noise)


def gains(effects: CameraEffects, frames: int, rng: np.random.Generator) -> np.ndarray:
    """(frames,) exposure gains from 1: log gain takes a random step each frame and auto-exposure
    pulls it back towards 0 with time constant :data:`AUTO_EXPOSURE_TAU` (an AR(1) process,
    stationary σ = exposure / sqrt(1 − ρ²), ρ = exp(−0.1 s / τ)); kept within :data:`GAIN_RANGE`."""
    steps = rng.normal(scale=effects.exposure, size=frames) if effects.exposure else np.zeros(frames)
    steps[0] = 0.0
    log_gain = np.empty(frames)
    level = 0.0
    for i, step in enumerate(steps):  # a few hundred frames: no filter library needed (its import costs seconds)
        level = step + AUTO_EXPOSURE_RHO * level
        log_gain[i] = level
    return np.clip(np.exp(log_gain), *GAIN_RANGE)


def vignetting(effects: CameraEffects, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 brightness factor: 1 at the centre, 1 − vignette in the corners."""
    width, height = size
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    r2 = ((u - (width - 1) / 2) ** 2 + (v - (height - 1) / 2) ** 2) / (((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2)
    return (1.0 - effects.vignette * r2).astype(np.float32)


def apply(
    image: np.ndarray, *, gain: float, falloff: np.ndarray | None, noise: float, rng: np.random.Generator,
    window: tuple[int, int, int, int] | None = None, size: tuple[int, int] | None = None,
) -> np.ndarray:
    """One frame through the camera: gain, vignetting, noise, then 8-bit rounding.

    Args:
      image: (H, W) uint8 rendered frame, or its ``window``.
      gain: this frame's exposure gain.
      falloff: :func:`vignetting`'s factor of the full frame, or None.
      noise: sensor noise σ in grey levels.
      rng: the sequence's effect stream.
      window: (left, top, width, height) of the full frame that ``image`` is; ``falloff`` is
        cut to it and the noise is drawn for the full frame and cut, so the stream and the
        pixels are the full frame's.
      size: (width, height) of the full frame, with ``window``.

    Returns:
      uint8 of ``image``'s shape.

    >>> frame = np.full((2, 3), 100, np.uint8)
    >>> apply(frame, gain=1.5, falloff=None, noise=0.0, rng=np.random.default_rng(0)).tolist()
    [[150, 150, 150], [150, 150, 150]]
    """
    if window is not None and size is None:
        raise ValueError("apply: a window needs the full frame's size")
    cut = np.s_[:, :] if window is None else np.s_[window[1] : window[1] + window[3], window[0] : window[0] + window[2]]
    out = image.astype(np.float32) * np.float32(gain)
    if falloff is not None:
        out *= falloff[cut]
    if noise:
        full = out.shape if window is None else (size[1], size[0])
        out += rng.normal(scale=noise, size=full).astype(np.float32)[cut]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def shutter_samples(shutter: float, frame_hz: float = 10.0) -> np.ndarray:
    """Times (in frames, relative to the frame's own) at which a shutter of ``shutter`` s is sampled.

    >>> shutter_samples(0.005).tolist()
    [-0.025, 0.0, 0.025]
    """
    if not shutter:
        return np.zeros(1)
    n = 1 + 2 * math.ceil(shutter / (2 * SHUTTER_STEP))  # odd: the frame's own pose is a sample
    return np.linspace(-0.5, 0.5, n) * shutter * frame_hz


def pose_at(poses: np.ndarray, t: float) -> np.ndarray:
    """(4, 4) pose at fractional frame ``t``: the relative motion of the frame interval
    around ``t`` (the first or last beyond the ends), scaled in its 6-DoF parameters.

    >>> p = geometry.chain(geometry.se3_from_6dof(np.tile([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], (2, 1))))
    >>> pose_at(p, 1.5)[:3, 3].round(6).tolist()
    [0.0, 0.0, 1.5]
    """
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) == 1:
        return poses[0]
    j = min(max(int(math.floor(t)), 0), len(poses) - 2)
    rel = geometry.relative_6dof(poses[j : j + 2])[0]
    return poses[j] @ geometry.se3_from_6dof((t - j) * rel)


def lens_maps(k: np.ndarray, distortion: tuple[float, float], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables for a lens: (raw_from_ideal, rectified_from_raw), each (H, W, 2) float32.

    ``raw_from_ideal`` gives, for each pixel of the distorted (raw) image, where it lies in the
    ideal pinhole image; ``rectified_from_raw`` is OpenCV's rectification map of the same lens
    back to the same K (``cv2.initUndistortRectifyMap``).
    """
    width, height = size
    coeffs = np.array([distortion[0], distortion[1], 0.0, 0.0], np.float64)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
    ideal = cv2.undistortPoints(pts, k, coeffs, P=k).reshape(height, width, 2)
    mx, my = cv2.initUndistortRectifyMap(k, coeffs, None, k, (width, height), cv2.CV_32FC1)
    return ideal.astype(np.float32), np.stack([mx, my], axis=-1)


def _taps(maps: np.ndarray, window: tuple[int, int, int, int], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The part (left, top, width, height) of a frame of ``size`` that bilinear remapping with
    ``maps`` reads on ``window``: the pixels its taps fall on, clamped to the frame as
    ``BORDER_REPLICATE`` clamps them, with 2 px to spare (the tables' fixed-point rounding)."""
    left, top, w, h = window
    part = maps[top : top + h, left : left + w]
    box = []
    for axis, n in ((0, size[0]), (1, size[1])):
        lo, hi = np.floor(np.nanmin(part[..., axis])), np.floor(np.nanmax(part[..., axis]))
        a = int(min(max(lo - 2, 0), n - 1))
        box.append((a, int(min(max(hi + 3, a + 1), n))))
    (u0, u1), (v0, v1) = box
    return u0, v0, u1 - u0, v1 - v0


def lens_source(maps: tuple[np.ndarray, np.ndarray], window: tuple[int, int, int, int], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The window (left, top, width, height) of the ideal frame that :func:`through_lens` needs
    to give ``window`` of the rectified frame (the distorted region the two remaps read)."""
    return _taps(maps[0], _taps(maps[1], window, size), size)


def _remap_part(image: np.ndarray, maps: np.ndarray, out: tuple[int, int, int, int], source: tuple[int, int, int, int]) -> np.ndarray:
    """``out`` of ``cv2.remap(full, maps)`` from ``image``, the ``source`` part of ``full``."""
    left, top, w, h = out
    part = maps[top : top + h, left : left + w]
    # Exact: every tap lies in ``source`` (or clamps to a frame edge that it shares), so a map value
    # minus the integer offset loses no bit and rounds to the same fixed-point tap.
    mx, my = part[..., 0] - np.float32(source[0]), part[..., 1] - np.float32(source[1])
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def through_lens(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], *, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """An ideal frame seen through a lens, then rectified (:func:`lens_maps`): (H, W) uint8.

    With ``window`` (left, top, width, height), ``image`` is the :func:`lens_source` window of
    the ideal frame and the result is ``window`` of the rectified frame, bit for bit.
    """
    if window is None:
        raw = cv2.remap(image, maps[0][..., 0], maps[0][..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return cv2.remap(raw, maps[1][..., 0], maps[1][..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    size = maps[0].shape[1::-1]
    raw_part = _taps(maps[1], window, size)
    source = _taps(maps[0], raw_part, size)
    if image.shape != (source[3], source[2]):
        raise ValueError(f"through_lens: the ideal image must be the {source} window of the frame (lens_source); got shape {image.shape}")
    raw = _remap_part(image, maps[0], raw_part, source)
    return _remap_part(raw, maps[1], window, raw_part)
