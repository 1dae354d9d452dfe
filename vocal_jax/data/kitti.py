"""KITTI odometry layout: read, write and validate it before any work is done.

Layout (docs/conventions.md §1)::

    ROOT/sequences/NN/image_0/000000.png …   grey left camera (image_2: colour left)
    ROOT/sequences/NN/calib.txt              P0: … P3: (3×4, row-major), Tr: (3×4)
    ROOT/sequences/NN/times.txt              one timestamp (s) a line
    ROOT/poses/NN.txt                        12 numbers a line: top 3×4 of T_w←c_i

Every problem is reported as a :class:`KittiFormatError` naming the file (and line, or image)
and what was expected, before any expensive work starts.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path

import cv2
import numpy as np

from vocal_jax import atomic

# KITTI writes poses with 7 significant digits, so RᵀR deviates from I by up to ~1e-6;
# 1e-4 accepts every real file while catching scrambled or hand-edited rotations.
ORTHONORMAL_TOL = 1e-4
# Larger translations (metres) are not a drive but a broken file; their squares would overflow
# the float64 arithmetic of the drift and ATE alignment (1e308 made the alignment spin for minutes).
MAX_POSE_VALUE = 1e12
CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")
CAMERAS = ("image_0", "image_2")
_IMAGE_NAME = re.compile(r"^(\d{6})\.png$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


class KittiFormatError(ValueError):
    """A KITTI-layout file or folder is missing or malformed; the message says where and why."""


class OverwriteError(FileExistsError):
    """Writing would replace existing data (a sequence, a ground-truth file); the message says how to proceed."""


@dataclasses.dataclass(frozen=True)
class KittiSequence:
    """A validated sequence: every image exists, one pose per image.

    Attributes:
      root: the dataset root (holding ``sequences/`` and ``poses/``).
      name: the two-digit sequence name, e.g. ``"00"``.
      images: (n,) paths of the frames, in order.
      poses: (n, 4, 4) world-from-camera poses, or None when the sequence has no pose file
        (KITTI's test sequences 11–21).
      intrinsics: (3, 3) camera matrix of the chosen camera (from P0 or P2).
      times: (n,) timestamps in seconds, or None when ``times.txt`` is absent.
    """

    root: Path
    name: str
    images: tuple[Path, ...]
    poses: np.ndarray | None
    intrinsics: np.ndarray
    times: np.ndarray | None

    def __len__(self) -> int:
        return len(self.images)


def _parse_numbers(path: Path, lineno: int, line: str) -> list[float]:
    try:
        return [float(tok) for tok in line.split()]
    except ValueError:
        raise KittiFormatError(f"{path}:{lineno}: expected numbers, got {line.strip()[:80]!r}") from None


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file.

    Accepts 12 numbers a line (the row-major top 3×4 of ``T_w←c``) or 13, where the first is a
    frame index or timestamp (strictly increasing) and is dropped. Every line must hold finite
    numbers of magnitude at most :data:`MAX_POSE_VALUE` and a rotation that is orthonormal
    with det +1 within :data:`ORTHONORMAL_TOL`.

    Args:
      path: the pose file.

    Returns:
      (n, 4, 4) float64 poses.

    Raises:
      KittiFormatError: naming the file and line of the first problem.
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"{path}: pose file not found")
    rows, stamps, columns = [], [], None
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            values = _parse_numbers(path, lineno, line)
            if len(values) not in (12, 13):
                raise KittiFormatError(f"{path}:{lineno}: expected 12 numbers (or 13 with a leading frame index), got {len(values)}")
            if columns is None:
                columns = len(values)
            elif len(values) != columns:
                raise KittiFormatError(f"{path}:{lineno}: expected {columns} numbers like the lines above, got {len(values)}")
            if not all(math.isfinite(v) for v in values):
                raise KittiFormatError(f"{path}:{lineno}: non-finite number in {line.strip()[:80]!r}")
            if columns == 13:
                if stamps and values[0] <= stamps[-1]:
                    raise KittiFormatError(f"{path}:{lineno}: the leading index {values[0]:g} does not increase (previous {stamps[-1]:g})")
                stamps.append(values[0])
                values = values[1:]
            big = next((v for v in values if abs(v) > MAX_POSE_VALUE), None)
            if big is not None:
                raise KittiFormatError(f"{path}:{lineno}: value {big:g} is out of range (|value| ≤ {MAX_POSE_VALUE:g} expected)")
            top = np.asarray(values, dtype=np.float64).reshape(3, 4)
            r = top[:, :3]
            err = np.abs(r.T @ r - np.eye(3)).max()
            det = np.linalg.det(r)
            if err > ORTHONORMAL_TOL or abs(det - 1.0) > ORTHONORMAL_TOL:
                raise KittiFormatError(
                    f"{path}:{lineno}: rotation is not orthonormal with det +1 "
                    f"(max |RᵀR − I| = {err:.2e}, det = {det:.6f}, tolerance {ORTHONORMAL_TOL:g})"
                )
            rows.append(top)
    if not rows:
        raise KittiFormatError(f"{path}: no pose lines")
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = np.stack(rows)
    poses[:, 3, 3] = 1.0
    return poses


def write_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write (n, 4, 4) poses as KITTI lines (12 numbers, no index column), atomically."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (n, 4, 4); got {poses.shape}")
    lines = [" ".join(f"{v:.9e}" for v in p[:3, :].reshape(-1)) for p in poses]
    atomic.write_text(Path(path), "\n".join(lines) + "\n")


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read ``calib.txt``: ``{"P0": (3, 4), …, "P3": (3, 4), "Tr": (3, 4)}``."""
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"{path}: calibration file not found")
    calib: dict[str, np.ndarray] = {}
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            key, sep, rest = line.partition(":")
            if not sep:
                raise KittiFormatError(f"{path}:{lineno}: expected 'NAME: 12 numbers', got {line.strip()[:80]!r}")
            values = _parse_numbers(path, lineno, rest)
            if len(values) != 12 or not all(math.isfinite(v) for v in values):
                raise KittiFormatError(f"{path}:{lineno}: {key.strip()} needs 12 finite numbers, got {len(values)}")
            calib[key.strip()] = np.asarray(values).reshape(3, 4)
    missing = [k for k in CALIB_KEYS[:4] if k not in calib]
    if missing:
        raise KittiFormatError(f"{path}: missing {', '.join(missing)} (expected lines {', '.join(CALIB_KEYS)})")
    return calib


def write_calib(path: str | os.PathLike, intrinsics: np.ndarray, *, baseline: float = 0.54) -> None:
    """Write a KITTI ``calib.txt`` for a rectified stereo pair with these intrinsics.

    P0/P2 are ``K [I | 0]``; P1/P3 the right cameras ``K [I | (−baseline, 0, 0)]``; Tr identity.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    left = np.hstack([k, np.zeros((3, 1))])
    right = left.copy()
    right[0, 3] = -k[0, 0] * baseline
    mats = {"P0": left, "P1": right, "P2": left, "P3": right, "Tr": np.eye(4)[:3]}
    text = "".join(f"{name}: " + " ".join(f"{v:.12e}" for v in m.reshape(-1)) + "\n" for name, m in mats.items())
    atomic.write_text(Path(path), text)


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Read ``times.txt``: (n,) seconds, one a line."""
    path = Path(path)
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            if line.strip():
                values = _parse_numbers(path, lineno, line)
                if len(values) != 1:
                    raise KittiFormatError(f"{path}:{lineno}: expected one timestamp, got {len(values)} numbers")
                out.append(values[0])
    return np.asarray(out)


def write_times(path: str | os.PathLike, n: int, *, hz: float = 10.0) -> None:
    """Write ``times.txt`` for n frames at a constant rate."""
    atomic.write_text(Path(path), "".join(f"{i / hz:.6e}\n" for i in range(n)))


def list_images(folder: str | os.PathLike) -> tuple[Path, ...]:
    """The frames of an image folder, checked to be named 000000.png, 000001.png, … with no gap."""
    folder = Path(folder)
    if not folder.is_dir():
        raise KittiFormatError(f"{folder}: image folder not found")
    indices = []
    for entry in os.listdir(folder):
        m = _IMAGE_NAME.match(entry)
        if m:
            indices.append(int(m.group(1)))
    if not indices:
        raise KittiFormatError(f"{folder}: no images named like 000000.png")
    indices.sort()
    for expected, got in enumerate(indices):
        if got != expected:
            raise KittiFormatError(f"{folder}: image names are not contiguous: {expected:06d}.png is missing (next is {got:06d}.png)")
    return tuple(folder / f"{i:06d}.png" for i in indices)


def read_image(path: str | os.PathLike, *, grey: bool = True) -> np.ndarray:
    """Decode a PNG frame, naming the file if it is corrupt or truncated.

    Returns:
      (H, W) uint8 when ``grey``, else (H, W, 3) uint8 BGR.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise KittiFormatError(f"{path}: cannot read image ({e.strerror})") from None
    if not data.startswith(_PNG_SIGNATURE):
        raise KittiFormatError(f"{path}: not a PNG file (bad signature)")
    # libpng decodes a truncated file partially and only warns; the IEND check catches it.
    if not data.rstrip(b"\x00").endswith(_PNG_IEND):
        raise KittiFormatError(f"{path}: truncated PNG (no IEND chunk)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if image is None:
        raise KittiFormatError(f"{path}: corrupt PNG (the decoder rejected it)")
    return image


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Encode a PNG atomically (temp file, then rename), so a crash never leaves a half file."""
    path = Path(path)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed for an array of shape {image.shape}, dtype {image.dtype}")
    atomic.write_bytes(path, buf.tobytes())


def split_skip(name: str) -> tuple[str, int]:
    """A sequence name and its frame skip: ``"05@2"`` is every second frame of ``05``.

    Raises:
      KittiFormatError: a skip that is not a whole number ≥ 1.

    >>> split_skip("05@2"), split_skip("05")
    (('05', 2), ('05', 1))
    """
    base, sep, skip = name.partition("@")
    if not sep:
        return name, 1
    if not skip.isdigit() or int(skip) < 1:
        raise KittiFormatError(f"sequence {name!r}: a frame skip is NAME@K with K a whole number ≥ 1, e.g. 05@2")
    return base, int(skip)


def open_sequence(root: str | os.PathLike, name: str, *, camera: str = "image_0", require_poses: bool = True) -> KittiSequence:
    """Open and validate ``ROOT/sequences/NAME``; ``NAME@K`` is every K-th frame of it.

    Checks: the image folder exists with contiguous names; ``calib.txt`` has P0–P3; the pose
    file (``ROOT/poses/NAME.txt``) has one valid line per image; ``times.txt`` (if present)
    has one line per image. Images are decoded later, one by one, by :func:`read_image`.

    ``NAME@K`` (docs/conventions.md §11) is the same drive K times as fast: frames 0, K, 2K, …
    with their own poses and times, so each pair's label is the motion over K frames.

    Raises:
      KittiFormatError: for the first problem found, naming the file.
    """
    base, skip = split_skip(name)
    if skip > 1:
        full = open_sequence(root, base, camera=camera, require_poses=require_poses)
        if len(full) <= skip:
            raise KittiFormatError(f"sequence {name!r}: {len(full)} frames hold no pair {skip} frames apart")
        return dataclasses.replace(
            full, name=name, images=full.images[::skip], poses=None if full.poses is None else full.poses[::skip],
            times=None if full.times is None else full.times[::skip],
        )
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}; got {camera!r}")
    root = Path(root)
    seq_dir = root / "sequences" / name
    if not seq_dir.is_dir():
        raise KittiFormatError(f"{seq_dir}: sequence folder not found (expected ROOT/sequences/{name}/)")
    images = list_images(seq_dir / camera)
    calib = read_calib(seq_dir / "calib.txt")
    intrinsics = calib["P0" if camera == "image_0" else "P2"][:, :3].copy()
    pose_path = root / "poses" / f"{name}.txt"
    poses = None
    if pose_path.is_file():
        poses = read_poses(pose_path)
        if len(poses) != len(images):
            raise KittiFormatError(f"{pose_path}: {len(poses)} pose lines but {len(images)} images in {seq_dir / camera}")
    elif require_poses:
        raise KittiFormatError(f"{pose_path}: pose file not found (needed for the labels of sequence {name})")
    times = None
    times_path = seq_dir / "times.txt"
    if times_path.is_file():
        times = read_times(times_path)
        if len(times) != len(images):
            raise KittiFormatError(f"{times_path}: {len(times)} timestamps but {len(images)} images in {seq_dir / camera}")
    return KittiSequence(root=root, name=name, images=images, poses=poses, intrinsics=intrinsics, times=times)


def list_sequences(root: str | os.PathLike) -> list[str]:
    """Names of the sequences under ``ROOT/sequences``, sorted."""
    folder = Path(root) / "sequences"
    if not folder.is_dir():
        raise KittiFormatError(f"{folder}: not found (expected a KITTI odometry root holding sequences/ and poses/)")
    return sorted(p.name for p in folder.iterdir() if p.is_dir())


