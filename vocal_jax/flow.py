"""Optical flow: Farneback between consecutive frames, the 224×224 window, the camera, the noise view.

docs/conventions.md §3: OpenCV Gunnar–Farneback with the paper's values, two channels (dx, dy) in
pixels of the source image; then the centre 224×224 window (top-left at row (H − 224) // 2, column
(W − 224) // 2), optionally reaching further down (:attr:`FlowWindow.below`), or a resize that
scales the vectors with the image. The window modes compute the flow on the window grown by
:data:`FLOW_MARGIN` px on each side (snapped to the pyramid's grid, clipped to the frame:
:meth:`FlowWindow.region`), not on the whole frame, optionally after a local contrast equalisation
(:func:`equalize_contrast`) and, for windows resized anyway, at a whole fraction of the frames'
resolution (:func:`farneback_scaled`). The second view for the contrastive loss is the flow plus N(0, σ²)
noise in the units the network sees, drawn on device. Frames of another camera than the one a
model is trained for are resampled to it first (:class:`Camera`, :func:`needs_resampling`, :func:`to_camera`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from vocal_jax.paper import AUGMENT_SIGMA, CROP_SIZE

if TYPE_CHECKING:
    import jax

FlowMode = Literal["crop", "resize", "crop_resize"]
FLOW_MODES: tuple[str, ...] = ("crop", "resize", "crop_resize")
# Context around the window that the window modes compute Farneback on (docs/conventions.md §3;
# measured by benchmarks/flow_margin.py).
FLOW_MARGIN = 32
# CLAHE's tile side (px) before Farneback (docs/conventions.md §3): a pixel size, not a grid, so
# that a full frame's region and a rendered training window of the same pixels get the same tiles.
EQUALIZE_TILE = 72


@dataclasses.dataclass(frozen=True)
class FarnebackParams:
    """``cv2.calcOpticalFlowFarneback`` settings; the defaults are the paper's (docs/conventions.md §3)."""

    pyr_scale: float = 0.5
    levels: int = 3
    winsize: int = 15
    iterations: int = 3
    poly_n: int = 5
    poly_sigma: float = 1.2
    flags: int = 0


@dataclasses.dataclass(frozen=True)
class FlowWindow:
    """How full-resolution flow becomes the network input.

    Attributes:
      mode: ``"crop"``: the centre ``crop``×``crop`` window (the default); ``"resize"``: the whole
        flow field resized to ``size``×``size`` (vectors scaled by the resize factors);
        ``"crop_resize"``: the centre crop, then resized to ``size`` (small CPU models).
      crop: side of the centre window in source pixels.
      size: side of the output; equals ``crop`` in ``"crop"`` mode. With ``below`` it is the
        output's width, and its height keeps the window's aspect (:attr:`shape`).
      margin: in the window modes, Farneback runs on the window grown by this many pixels on
        each side (edges snapped outwards to the pyramid's 2^levels grid, clipped to the frame:
        :meth:`region`); a margin as large as the frame gives the full-frame flow. Unused in
        ``"resize"`` mode.
      below: in the window modes, source rows the window reaches below the centre square: it is
        ``crop`` wide and ``crop + below`` tall, its top-left corner the square's (0: the
        square, the default; docs/conventions.md §3).
      equalize: the clip limit of the local contrast equalisation both frames get, on the
        region Farneback runs on, before the flow (:func:`equalize_contrast`; 0: none, the
        paper's; docs/conventions.md §3).
      scale: Farneback runs on the (equalised) region shrunk by this whole factor, pixel blocks
        averaged, and its field is brought back to source pixels (:func:`farneback_scaled`;
        1: full resolution, the paper's). Only where the window is resized anyway
        (``"crop_resize"``, ``"resize"``; docs/conventions.md §3).
    """

    mode: FlowMode = "crop"
    crop: int = CROP_SIZE
    size: int = CROP_SIZE
    margin: int = FLOW_MARGIN
    below: int = 0
    equalize: float = 0.0
    scale: int = 1

    def __post_init__(self) -> None:
        if self.mode not in FLOW_MODES:
            raise ValueError(f"flow mode must be 'crop', 'resize' or 'crop_resize'; got {self.mode!r}")
        if self.mode == "crop" and self.size != self.crop:
            raise ValueError(f"in 'crop' mode the output size ({self.size}) must equal the crop ({self.crop})")
        if self.crop <= 0 or self.size <= 0:
            raise ValueError(f"crop and size must be positive; got crop={self.crop}, size={self.size}")
        if not isinstance(self.margin, int) or self.margin < 0:
            raise ValueError(f"the flow margin must be a whole number of pixels ≥ 0; got {self.margin!r}")
        if not isinstance(self.below, int) or self.below < 0:
            raise ValueError(f"the rows below the window must be a whole number of pixels ≥ 0; got {self.below!r}")
        if not isinstance(self.equalize, (int, float)) or not 0 <= self.equalize < float("inf"):
            raise ValueError(f"the contrast equalisation's clip limit must be a finite number ≥ 0 (0: none); got {self.equalize!r}")
        if isinstance(self.scale, bool) or not isinstance(self.scale, int) or self.scale < 1:
            raise ValueError(f"the flow's scale must be a whole number ≥ 1 (1: Farneback at full resolution); got {self.scale!r}")
        if self.mode == "crop" and self.scale != 1:
            raise ValueError(f"the crop mode feeds the network full-resolution flow: its scale must be 1 (got {self.scale}); use crop_resize")
        if self.mode == "resize" and self.below:
            raise ValueError(f"the resize mode takes the whole frame: it has no rows below a window (got below={self.below})")

    @property
    def rows(self) -> int:
        """Source rows of the window (``crop + below``; unused in ``"resize"`` mode)."""
        return self.crop + self.below

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the network input.

        >>> FlowWindow().shape, FlowWindow("crop_resize", 224, 64, below=64).shape
        ((224, 224), (82, 64))
        """
        if self.below == 0:
            return self.size, self.size
        return round(self.size * self.rows / self.crop), self.size

    def corner(self, height: int, width: int) -> tuple[int, int]:
        """(row, column) of the window's top-left corner in a (height, width) frame: the centre
        square's, as :func:`center_crop` cuts it."""
        return (height - self.crop) // 2, (width - self.crop) // 2

    def region(self, height: int, width: int, params: FarnebackParams = FarnebackParams()) -> tuple[int, int, int, int]:
        """The part of a (height, width) frame that Farneback runs on: (top, bottom, left, right).

        The whole frame in ``"resize"`` mode; else the window (top-left at row
        ``(height − crop) // 2``, column ``(width − crop) // 2``, as :func:`center_crop`) grown
        by ``margin`` on each side, its edges moved outwards to multiples of 2^levels px of the
        frame (the pyramid's coarsest step), and clipped to the frame (docs/conventions.md §3).

        >>> FlowWindow().region(376, 1241)
        (40, 336, 472, 768)
        >>> FlowWindow(margin=100).region(376, 1241)
        (0, 376, 408, 832)
        >>> FlowWindow("resize", size=64).region(376, 1241)
        (0, 376, 0, 1241)
        >>> FlowWindow(below=64).region(376, 1241)
        (40, 376, 472, 768)
        """
        if self.mode == "resize":
            return 0, height, 0, width
        step = 1 << params.levels
        top, left = self.corner(height, width)
        r0, c0 = max(0, top - self.margin), max(0, left - self.margin)
        r1, c1 = top + self.rows + self.margin, left + self.crop + self.margin
        return r0 - r0 % step, min(height, -(-r1 // step) * step), c0 - c0 % step, min(width, -(-c1 // step) * step)

    def check_frames(self, size: tuple[int, int], where: str, *, hint: str | None = None) -> None:
        """Refuse frames of ``size`` (width, height) that the window does not fit in.

        Args:
          size: (width, height) of the frames.
          where: what holds them, for the message (a file, a footage source or a setting).
          hint: what to do about it (default: choose a smaller crop or the resize mode).

        Raises:
          WindowError: naming ``where``, the frame size and the window.
        """
        width, height = size
        if self.mode != "resize" and not self.fits(height, width):
            if hint is None:
                smaller = "data.crop / data.crop_below: choose a smaller window" if self.below else f"data.crop / --crop: choose a crop of at most {min(width, height)}"
                hint = f"{smaller}, or the resize mode"
            raise WindowError(f"{where}: frames are {width}×{height}, smaller than the {self.describe()} flow window ({hint})")

    def fits(self, height: int, width: int) -> bool:
        """Whether the window lies inside a (height, width) frame (always in ``"resize"`` mode)."""
        if self.mode == "resize":
            return True
        top, _ = self.corner(height, width)
        return self.crop <= width and self.crop <= height and top + self.rows <= height

    def describe(self) -> str:
        """The window in source pixels, ``"224×224"`` or ``"224×288 (64 rows below the centre square)"``."""
        if self.below == 0:
            return f"{self.crop}×{self.crop}"
        return f"{self.crop}×{self.rows} ({self.below} rows below the centre square)"


class WindowError(ValueError):
    """Frames smaller than the flow window they must be cut from."""


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera: focal lengths and principal point (pixels), its frame size, and how far
    it looks below the direction the car travels.

    A model is trained for one camera (:class:`vocal_jax.checkpoints.Meta` stores it): a
    camera with another focal length scales every translation flow, one whose principal
    point sits elsewhere in its frame shows the centre window other rays, and one mounted
    looking down sees the road nearer in every row, so a model trained level reads it fast
    (about 10 % a degree; docs/conventions.md §3).

    Attributes:
      pitch: radians the optical axis looks below the direction of travel (the mount; the
        renders' camera looks along it: 0). Positive: looking down.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    pitch: float = 0.0

    @classmethod
    def from_matrix(cls, k: np.ndarray, size: tuple[int, int], *, pitch: float = 0.0) -> Camera:
        """From a (3, 3) camera matrix, the (width, height) of its frames and its mount's pitch (rad)."""
        k = np.asarray(k, np.float64)
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(size[0]), int(size[1]), float(pitch))

    @property
    def matrix(self) -> np.ndarray:
        """The (3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def rotation_to(self, target: Camera) -> np.ndarray:
        """(3, 3) the rotation taking this camera's coordinates (x right, y down, z forward) to
        ``target``'s, both on the same car: about x, by the difference of their pitches.

        >>> Camera(500.0, 500.0, 0.0, 0.0, 10, 10, pitch=0.1).rotation_to(Camera(500.0, 500.0, 0.0, 0.0, 10, 10)).round(3)[1:].tolist()
        [[0.0, 0.995, 0.1], [0.0, -0.1, 0.995]]
        """
        a = target.pitch - self.pitch
        return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])

    def window_rays(self, window: FlowWindow) -> tuple[float, ...]:
        """What fixes the rays the network window sees: the focal lengths, the window's
        top-left corner relative to the principal point (the whole frame in ``"resize"``
        mode, whose size then matters too), and the pitch (as pixels at the principal point)."""
        turn = self.fy * self.pitch
        if window.mode == "resize":
            return self.fx, self.fy, -self.cx, -self.cy, self.width, self.height, turn
        top, left = window.corner(self.height, self.width)
        return self.fx, self.fy, left - self.cx, top - self.cy, turn

    def describe(self) -> str:
        """One line: ``fx … fy … cx … cy … (W×H)``, and the pitch where the camera has one."""
        pitch = f", looking {np.degrees(self.pitch):.2f}° below its travel" if self.pitch else ""
        return f"fx {self.fx:.2f} fy {self.fy:.2f} cx {self.cx:.2f} cy {self.cy:.2f} ({self.width}×{self.height}){pitch}"

    def scaled(self, size: tuple[int, int]) -> Camera:
        """This camera's frames resized to ``size`` (width, height)."""
        sx, sy = size[0] / self.width, size[1] / self.height
        # Pixel centres: x' + 0.5 = (x + 0.5)·s (OpenCV's resize).
        return Camera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, int(size[0]), int(size[1]), self.pitch)


CAMERA_TOL_PX = 0.01
"""Window rays that differ by less than this (pixels, or focal length × relative change) are the same."""


def needs_resampling(source: Camera, target: Camera, window: FlowWindow) -> bool:
    """Whether frames of ``source`` must be resampled to ``target`` before the flow: their
    windows see other rays (a cropped frame of the same camera whose window is the same, such
    as the rendered training windows, needs none).

    >>> full = Camera(718.856, 718.856, 607.19, 185.22, 1241, 376)
    >>> crop = Camera(718.856, 718.856, 607.19 - 472, 185.22 - 40, 296, 296)
    >>> needs_resampling(crop, full, FlowWindow()), needs_resampling(dataclasses.replace(full, fx=707.09, fy=707.09), full, FlowWindow())
    (False, True)
    """
    a, b = source.window_rays(window), target.window_rays(window)
    return len(a) != len(b) or any(abs(x - y) > CAMERA_TOL_PX for x, y in zip(a, b))


def resampling_note(where: str, source: Camera, target: Camera) -> str:
    """The one line that says frames of ``where`` are resampled from ``source`` to ``target``."""
    return f"{where}: {source.describe()}, the model's {target.describe()}: frames resampled to the model's camera before the flow"


def to_camera(frame: np.ndarray, source: Camera, target: Camera) -> np.ndarray:
    """A frame of ``source`` as ``target`` would see it: (target.height, target.width) uint8.

    Every target pixel looks along its ray into the source frame (``K_target · R · K_source⁻¹``,
    R the mounts' rotation :meth:`Camera.rotation_to`; bilinear); rays outside the source frame
    take its nearest edge pixel.
    """
    h = target.matrix @ source.rotation_to(target) @ np.linalg.inv(source.matrix)
    return cv2.warpPerspective(frame, h, (target.width, target.height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def equalize_contrast(frame: np.ndarray, clip: float, tile: int = EQUALIZE_TILE) -> np.ndarray:
    """A grey frame with its contrast equalised locally (CLAHE), as Farneback then sees it: faint
    texture (real asphalt, dark foliage), where Farneback finds little flow, is lifted (§3).

    Args:
      frame: (H, W) uint8 grey frame.
      clip: CLAHE's clip limit (> 0; larger lifts more).
      tile: tile side in pixels; the grid is ⌈H / tile⌉ × ⌈W / tile⌉ tiles.

    Returns:
      (H, W) uint8.

    >>> import numpy as np
    >>> dark = (np.arange(64 * 64).reshape(64, 64) % 7 + 40).astype(np.uint8)
    >>> int(np.ptp(dark)), int(np.ptp(equalize_contrast(dark, 4.0))) > 6
    (6, True)
    """
    h, w = frame.shape
    return cv2.createCLAHE(clipLimit=float(clip), tileGridSize=(-(-w // tile), -(-h // tile))).apply(frame)


# OpenCV builds a pyramid level only while the frames, shrunk to it, are at least this many
# pixels on both sides; on smaller frames it silently builds fewer levels than asked.
OPENCV_MIN_LEVEL = 32


def pyramid_side(params: FarnebackParams = FarnebackParams()) -> int:
    """The smallest frame side (px) on which OpenCV builds every level ``params`` asks for (§3).

    >>> pyramid_side()  # 32 / 0.5³
    256
    """
    return math.ceil(OPENCV_MIN_LEVEL / params.pyr_scale**params.levels - 1e-9) if params.levels > 0 else 0


def farneback(prev: np.ndarray, nxt: np.ndarray, params: FarnebackParams = FarnebackParams()) -> np.ndarray:
    """Dense Farneback flow from frame ``prev`` to frame ``nxt``, with every pyramid level asked for.

    Frames smaller than :func:`pyramid_side` on a side are first grown to it by copies of their
    edge pixels, rows above them and columns on both sides, and the field is cut back to them
    (docs/conventions.md §3): otherwise OpenCV drops the coarse levels, and with them the large
    displacements (the road at speed). No row is added below: a copied bottom row would pull the
    road's vertical flow there towards zero.

    Args:
      prev: (H, W) uint8 grey frame i.
      nxt: (H, W) uint8 grey frame i+1.
      params: the Farneback settings (the paper's by default).

    Returns:
      (H, W, 2) float32 flow (dx, dy) in pixels: pixel (u, v) of ``prev`` moves to
      (u + dx, v + dy) in ``nxt``.

    >>> import numpy as np
    >>> a = np.random.default_rng(0).integers(0, 255, (64, 64), dtype=np.uint8)
    >>> farneback(a, a).shape
    (64, 64, 2)
    """
    if prev.shape != nxt.shape or prev.ndim != 2:
        raise ValueError(f"farneback needs two grey frames of the same (H, W) shape; got {prev.shape} and {nxt.shape}")
    h, w = prev.shape
    side = pyramid_side(params)
    above, across = max(0, side - h), max(0, side - w)
    if above or across:
        left = across // 2
        prev, nxt = (cv2.copyMakeBorder(f, above, 0, left, across - left, cv2.BORDER_REPLICATE) for f in (prev, nxt))
    flow = cv2.calcOpticalFlowFarneback(
        prev, nxt, None, params.pyr_scale, params.levels, params.winsize, params.iterations, params.poly_n, params.poly_sigma, params.flags
    )
    return flow if not (above or across) else np.ascontiguousarray(flow[above:, left : left + w])


def farneback_scaled(prev: np.ndarray, nxt: np.ndarray, scale: int, params: FarnebackParams = FarnebackParams()) -> np.ndarray:
    """Farneback at 1/``scale`` of the frames' resolution, its field in their pixels (§3).

    Both frames are shrunk by averaging ``scale``×``scale`` blocks (their far edges first
    padded by repetition to a whole block), :func:`farneback` runs on them, and the field is
    multiplied by ``scale`` and resized back bilinearly (pixel centres aligned), cut to the
    frames' size. ``scale`` 1 is :func:`farneback` itself. Each halving costs about a quarter:
    a flow that is resized to a small network input anyway loses little (benchmarks/RESULTS.md).

    Args:
      prev: (H, W) uint8 grey frame i.
      nxt: (H, W) uint8 grey frame i+1.
      scale: whole shrink factor ≥ 1.
      params: the Farneback settings, applied at the shrunk resolution.

    Returns:
      (H, W, 2) float32 flow (dx, dy) in pixels of the frames.

    >>> import numpy as np
    >>> a = np.random.default_rng(0).integers(0, 255, (64, 64), dtype=np.uint8)
    >>> farneback_scaled(a, a, 2).shape
    (64, 64, 2)
    """
    if scale == 1:
        return farneback(prev, nxt, params)
    h, w = prev.shape
    ph, pw = -h % scale, -w % scale

    def shrink(frame: np.ndarray) -> np.ndarray:
        if ph or pw:
            frame = cv2.copyMakeBorder(frame, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
        # INTER_AREA at a whole factor is the block mean.
        return cv2.resize(frame, ((w + pw) // scale, (h + ph) // scale), interpolation=cv2.INTER_AREA)

    small = farneback(shrink(prev), shrink(nxt), params) * np.float32(scale)
    return cv2.resize(small, (w + pw, h + ph), interpolation=cv2.INTER_LINEAR)[:h, :w]


def center_crop(flow: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """The centre ``size``×``size`` window of an (H, W, C) field (docs/conventions.md §3's anchor).

    Raises:
      ValueError: when the field is smaller than the window.
    """
    h, w = flow.shape[:2]
    if h < size or w < size:
        raise ValueError(f"cannot crop {size}×{size} from a {w}×{h} flow field (frames too small for this crop)")
    top, left = FlowWindow("crop", size, size).corner(h, w)
    return flow[top : top + size, left : left + size]


def resize_flow(flow: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize an (H, W, 2) flow field, scaling dx by width/W and dy by height/H."""
    h, w = flow.shape[:2]
    # INTER_AREA averages when shrinking, the flow analogue of a camera's pixel integration.
    interp = cv2.INTER_AREA if width < w and height < h else cv2.INTER_LINEAR
    out = cv2.resize(flow, (width, height), interpolation=interp)
    out[..., 0] *= width / w
    out[..., 1] *= height / h
    return out


def cut_window(flow: np.ndarray, window: FlowWindow = FlowWindow()) -> np.ndarray:
    """Apply a :class:`FlowWindow`: full-resolution (H, W, 2) → (*window.shape, 2) float32."""
    rows, cols = window.shape
    if window.mode == "resize":
        return np.ascontiguousarray(resize_flow(flow, cols, rows), dtype=np.float32)
    h, w = flow.shape[:2]
    if not window.fits(h, w):
        raise ValueError(f"cannot cut the {window.describe()} window from a {w}×{h} flow field (frames too small for this window)")
    top, left = window.corner(h, w)
    return _to_input(flow[top : top + window.rows, left : left + window.crop], window)


def _to_input(piece: np.ndarray, window: FlowWindow) -> np.ndarray:
    """The window's (rows, crop, 2) source-pixel flow as the network input (*window.shape, 2)."""
    if window.mode == "crop_resize":
        piece = resize_flow(np.ascontiguousarray(piece), window.shape[1], window.shape[0])
    return np.ascontiguousarray(piece, dtype=np.float32)


def region_flow(
    prev: np.ndarray, nxt: np.ndarray, window: FlowWindow = FlowWindow(), params: FarnebackParams = FarnebackParams()
) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Farneback as :func:`pair_flow` runs it, before the window is cut: the flow on the region.

    Farneback runs on ``window.region`` of the frames (the window plus ``window.margin`` in the window
    modes, the whole frame in ``"resize"`` mode, or where the window does not fit; docs/conventions.md
    §3), each first equalised by :func:`equalize_contrast` where ``window.equalize`` is set, at
    1/``window.scale`` of their resolution (:func:`farneback_scaled`).

    Returns:
      ``(flow, (top, bottom, left, right))``: the region's (bottom − top, right − left, 2) float32
      flow in frame pixels, and the region in the frames.
    """
    if prev.shape != nxt.shape or prev.ndim != 2:
        raise ValueError(f"the flow of a pair needs two grey frames of the same (H, W) shape; got {prev.shape} and {nxt.shape}")
    h, w = prev.shape
    region = window.region(h, w, params)
    if region != (0, h, 0, w) and not window.fits(h, w):  # too small: cut_window's error, on the whole frame
        region = (0, h, 0, w)
    top, bottom, left, right = region
    if region != (0, h, 0, w):
        prev, nxt = np.ascontiguousarray(prev[top:bottom, left:right]), np.ascontiguousarray(nxt[top:bottom, left:right])
    if window.equalize:
        prev, nxt = equalize_contrast(prev, window.equalize), equalize_contrast(nxt, window.equalize)
    return farneback_scaled(prev, nxt, window.scale, params), region


def pair_flow(prev: np.ndarray, nxt: np.ndarray, window: FlowWindow = FlowWindow(), params: FarnebackParams = FarnebackParams()) -> np.ndarray:
    """The network window of the flow from grey frame ``prev`` to ``nxt``: (*window.shape, 2) float32.

    :func:`region_flow`, then :func:`cut_window`.
    """
    f, (top, bottom, left, right) = region_flow(prev, nxt, window, params)
    if (top, bottom, left, right) == (0, prev.shape[0], 0, prev.shape[1]):
        return cut_window(f, window)
    # The frame's window, in the region's coordinates (the snapping may put it off-centre).
    row, col = window.corner(*prev.shape)
    row, col = row - top, col - left
    return _to_input(f[row : row + window.rows, col : col + window.crop], window)


def augment(key: jax.Array, flow: jax.Array, sigma: float = AUGMENT_SIGMA) -> jax.Array:
    """The second contrastive view: ``flow + N(0, sigma²)``, drawn on device.

    Args:
      key: a PRNG key.
      flow: (..., H, W, 2) flow in the units the network sees.
      sigma: the noise standard deviation (the paper's 0.05, docs/conventions.md §3).

    Returns:
      An array of the same shape and dtype.

    >>> import jax, jax.numpy as jnp
    >>> augment(jax.random.key(0), jnp.zeros((2, 8, 8, 2))).shape
    (2, 8, 8, 2)
    """
    # Imported here: flow-preparation workers import this module and need no JAX (1.4 s each).
    import jax
    import jax.numpy as jnp

    flow = jnp.asarray(flow)
    # Drawn with the flow's own sharding: with threefry's partitionable mode the values do
    # not depend on how the batch is split over devices.
    noise = jax.random.normal(key, flow.shape, jnp.float32, out_sharding=jax.typeof(flow).sharding) * sigma
    return (flow.astype(jnp.float32) + noise).astype(flow.dtype)
