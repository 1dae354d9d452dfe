"""Footage: the frames of a KITTI sequence, an image folder or a video, and their streamed flow.

A source is opened and checked before any work (it exists, holds at least two frames, all of
one size) and then read lazily, one frame at a time; :func:`stream_flows` computes the flow of
consecutive frames on worker processes with a bounded number of pairs in flight. So memory
does not grow with the length of the footage, and nothing is cached on disk.

Frames are grey uint8 (colour is converted), resampled to the model's camera when
:func:`stream_flows` is given one (docs/conventions.md §3). Timestamps, in seconds: ``times.txt`` (KITTI),
the video's own (``CAP_PROP_POS_MSEC``), or frame index ÷ ``fps``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from functools import partial
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from vocal_jax.data import kitti
from vocal_jax.flow import Camera, FarnebackParams, FlowWindow, pair_flow, to_camera
from vocal_jax.workers import WorkerPool

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_FPS = 10.0
"""Frame rate assumed where the footage has no timestamps (KITTI's)."""
# Pairs in flight per worker: enough to keep every worker busy while the main process decodes.
PAIRS_PER_WORKER = 2

Frame = np.ndarray


class FootageError(ValueError):
    """Footage that cannot be used: missing, unreadable, too short, or of mixed frame sizes."""


@dataclasses.dataclass(frozen=True)
class Footage:
    """An opened, checked source of frames.

    Attributes:
      name: the output name (``NN`` for a KITTI sequence; the folder's or video's stem).
      source: the path it reads, for messages.
      size: (width, height) of every frame, in pixels.
      count: the number of frames it yields (a video's container count, which may be off by
        a frame or two; the stream's own count is what the outputs use).
      fps: frames per second for timestamps when ``times`` is None.
      times: (count,) timestamps in seconds, or None (then the stream's or index ÷ fps).
      frames: a fresh iterator of ``(grey frame (H, W) uint8, timestamp or None)``.
      camera: its camera (KITTI: ``calib.txt``; image folders and videos: as the command line
        gives it, else None: unknown).
    """

    name: str
    source: Path
    size: tuple[int, int]
    count: int
    fps: float
    times: np.ndarray | None
    frames: Callable[[], Iterator[tuple[Frame, float | None]]]
    camera: Camera | None = None


def _grey(image: np.ndarray) -> Frame:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header only (no decode)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError) as e:
        raise FootageError(f"{path}: not a readable image ({e})") from None


def _check_sizes(paths: tuple[Path, ...], where: Path) -> tuple[int, int]:
    if len(paths) < 2:
        raise FootageError(f"{where}: {len(paths)} frame(s); the flow needs at least two")
    size = image_size(paths[0])
    for p in paths[1:]:
        other = image_size(p)
        if other != size:
            raise FootageError(f"{p}: frame size {other[0]}×{other[1]} differs from the first frame's {size[0]}×{size[1]} ({paths[0].name})")
    return size


def _read_images(paths: tuple[Path, ...], times: np.ndarray | None) -> Iterator[tuple[Frame, float | None]]:
    for k, p in enumerate(paths):
        if p.suffix.lower() == ".png":
            frame = kitti.read_image(p)  # names a truncated or corrupt PNG
        else:
            frame = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if frame is None:
                raise FootageError(f"{p}: corrupt image (the decoder rejected it)")
        yield frame, None if times is None else float(times[k])


def kitti_footage(root: str | os.PathLike, name: str, *, fps: float = DEFAULT_FPS) -> Footage:
    """``ROOT/sequences/NAME/image_0`` (poses not needed), timed by its ``times.txt`` if present."""
    seq = kitti.open_sequence(root, name, require_poses=False)
    size = _check_sizes(seq.images, seq.root / "sequences" / name)
    return Footage(name, seq.root / "sequences" / name, size, len(seq), fps, seq.times, lambda: _read_images(seq.images, seq.times),
                   Camera.from_matrix(seq.intrinsics, size))


def image_footage(folder: str | os.PathLike, *, fps: float = DEFAULT_FPS, name: str | None = None) -> Footage:
    """Every png/jpg of ``folder``, sorted by name, grey or colour (→ grey), timed by ``fps``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FootageError(f"{folder}: image folder not found")
    paths = tuple(sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()))
    if not paths:
        raise FootageError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    size = _check_sizes(paths, folder)
    return Footage(name or folder.name, folder, size, len(paths), fps, None, lambda: _read_images(paths, None))


def video_footage(path: str | os.PathLike, *, every: int = 1, fps: float | None = None, name: str | None = None) -> Footage:
    """Anything OpenCV's ``VideoCapture`` reads, keeping every ``every``-th frame.

    Timestamps are the video's own (``CAP_PROP_POS_MSEC``), or index ÷ ``fps`` when given.
    """
    path = Path(path)
    if every < 1:
        raise FootageError(f"--every must be at least 1; got {every}")
    if not path.is_file():
        raise FootageError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    ok, first = cap.read() if cap.isOpened() else (False, None)
    if not ok:
        cap.release()
        raise FootageError(f"{path}: OpenCV cannot read a frame of this video (not a video, or a codec it lacks)")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    native = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    cap.release()
    kept = -(-count // every) if count > 0 else 0
    if 0 < kept < 2:
        raise FootageError(f"{path}: {kept} frame(s) after --every {every}; the flow needs at least two")
    rate = fps or (native / every if native > 0 else DEFAULT_FPS)
    height, width = first.shape[:2]

    def frames() -> Iterator[tuple[Frame, float | None]]:
        cap = cv2.VideoCapture(str(path))
        try:
            index = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    return
                if index % every == 0:
                    stamp = None if fps else cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    if frame.shape[:2] != (height, width):
                        raise FootageError(f"{path}: frame {index} is {frame.shape[1]}×{frame.shape[0]}, the first {width}×{height}")
                    yield _grey(frame), stamp
                index += 1
        finally:
            cap.release()

    return Footage(name or path.stem, path, (width, height), kept, rate, None, frames)


def given_camera(size: tuple[int, int], *, calib: str | os.PathLike | None = None, fx: float | None = None, fy: float | None = None,
                 cx: float | None = None, cy: float | None = None) -> Camera:
    """The camera of an image folder or video of ``size`` (width, height), as its user gives it.

    Either ``calib``, a KITTI ``calib.txt`` whose ``P0`` is the camera, or ``fx`` (pixels) with
    ``fy`` (default ``fx``) and the principal point ``cx``, ``cy`` (default the frame's centre).

    >>> given_camera((1241, 376), fx=718.856).cx
    620.0
    """
    if calib is not None:
        if any(v is not None for v in (fx, fy, cx, cy)):
            raise FootageError("give the camera as --calib or as --fx/--fy/--cx/--cy, not both")
        return Camera.from_matrix(kitti.read_calib(calib)["P0"][:, :3], size)
    if fx is None:
        raise FootageError("--fy/--cx/--cy need --fx (the focal length in pixels)")
    if fx <= 0 or (fy is not None and fy <= 0):
        raise FootageError("--fx and --fy are focal lengths in pixels and must be positive")
    width, height = size
    return Camera(fx, fy or fx, (width - 1) / 2 if cx is None else cx, (height - 1) / 2 if cy is None else cy, width, height)


def _resize(frame: Frame, size: tuple[int, int] | None) -> Frame:
    return frame if size is None or (frame.shape[1], frame.shape[0]) == size else cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def stream_flows(
    footage: Footage,
    *,
    window: FlowWindow,
    params: FarnebackParams = FarnebackParams(),
    workers: int | WorkerPool = 1,
    resize: tuple[int, int] | None = None,
    resample: tuple[Camera, Camera] | None = None,
    times: list[float] | None = None,
    in_flight: int | None = None,
) -> Iterator[np.ndarray]:
    """The network window of the flow of every consecutive pair, in order, computed as it is read.

    Args:
      footage: an opened source.
      window: the window the model was trained on.
      params: the Farneback settings.
      workers: flow processes (≤ 1: in this process), or a pool to share.
      in_flight: at most this many pairs are computed ahead of the consumer (default
        ``PAIRS_PER_WORKER · workers``), so memory is bounded whatever the length; a consumer
        that works on batches (the model) asks for a batch more, so the workers compute the
        next batch while it runs.
      resize: (width, height) to resize every frame to before the flow, or None.
      resample: (the frames' camera after ``resize``, the model's): every frame is resampled
        to the model's camera before the flow (:func:`vocal_jax.flow.to_camera`), or None.
      times: if given, each frame's timestamp (or None) is appended to it as it is read.

    Yields:
      (S, S, 2) float32 flow windows, one per pair.
    """
    frames = footage.frames()

    def pairs() -> Iterator[tuple[Frame, Frame]]:
        prev = None
        for frame, stamp in frames:
            frame = _resize(frame, resize)
            if resample is not None:
                frame = to_camera(frame, *resample)
            if times is not None:
                times.append(stamp)
            if prev is not None:
                yield prev, frame
            prev = frame

    calls = (partial(pair_flow, prev, nxt, window, params) for prev, nxt in pairs())
    with contextlib.nullcontext(workers) if isinstance(workers, WorkerPool) else WorkerPool(workers) as pool:
        yield from pool.ordered(calls, in_flight=in_flight or PAIRS_PER_WORKER * pool.workers)
