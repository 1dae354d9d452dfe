"""Baselines on the same frames: classical monocular VO, and constant mean motion.

Classical VO (the textbook pipeline, as in VISO2-M-style monocular odometry): Shi–Tomasi
corners in frame i, pyramidal Lucas–Kanade tracking into frame i+1 (kept only if the backward
track returns within a pixel), the essential matrix by RANSAC, ``cv2.recoverPose`` for the
rotation and the translation direction. Monocular geometry cannot see metric scale, so each
pair's translation length is taken from the ground truth, as is usual for such baselines
(the report says so). Where too few corners survive, the previous motion is repeated.

Constant mean motion predicts the training split's mean of every DoF for every pair: the
bar a learned model must clear.

The classical baseline of a sequence depends on its frames, calibration and ground truth only,
not on the model, so ``eval`` keeps it beside the sequence's flow cache (:func:`save_classical`)
and reads it back on the next evaluation of the same frames (:func:`load_classical`): it is two
thirds of eval's CPU time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from vocal_jax import atomic, geometry
from vocal_jax.data import kitti

# Shi–Tomasi and LK settings sized for KITTI-like 1241×376 frames.
MAX_CORNERS = 1000
CORNER_QUALITY = 0.01
CORNER_DISTANCE = 8
LK_WINDOW = (21, 21)
LK_LEVELS = 3
FORWARD_BACKWARD_PX = 0.5
MIN_TRACKS = 8
# MAGSAC refines its final model; plain RANSAC (cv2.RANSAC) does not and is ~4× less accurate
# in rotation on our rendered KITTI replays (benchmarks/RESULTS.md, render section).
ESSENTIAL_METHOD = cv2.USAC_MAGSAC
RANSAC_PROB = 0.999
RANSAC_THRESHOLD_PX = 0.5


@dataclasses.dataclass(frozen=True)
class PairMotion:
    """One pair's estimate: ``motion`` (4, 4) camera i+1 in camera i's frame, unit translation."""

    motion: np.ndarray
    tracks: int
    inliers: int
    ok: bool


def track_corners(prev: np.ndarray, nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``prev`` and where they are in ``nxt``: two (m, 2) float32 arrays.

    Only tracks whose backward track (nxt → prev) lands within ``FORWARD_BACKWARD_PX`` survive.
    """
    corners = cv2.goodFeaturesToTrack(prev, MAX_CORNERS, CORNER_QUALITY, CORNER_DISTANCE)
    if corners is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    lk = dict(winSize=LK_WINDOW, maxLevel=LK_LEVELS, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(prev, nxt, corners, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(nxt, prev, fwd, None, **lk)
    good = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - corners)[:, 0], axis=1) < FORWARD_BACKWARD_PX)
    return corners[good, 0], fwd[good, 0]


def pair_motion(prev: np.ndarray, nxt: np.ndarray, intrinsics: np.ndarray, *, method: int = ESSENTIAL_METHOD) -> PairMotion:
    """Relative motion of one grey frame pair from the essential matrix (unit translation).

    Args:
      prev: (H, W) uint8 frame i.
      nxt: (H, W) uint8 frame i+1.
      intrinsics: (3, 3) camera matrix.
      method: the robust estimator of ``cv2.findEssentialMat`` (USAC_MAGSAC by default).
    """
    # OpenCV 5's USAC estimators find no model at all when the camera matrix is a strided view
    # (``P[:, :3]`` of a KITTI projection), while plain RANSAC reads the same view correctly.
    intrinsics = np.ascontiguousarray(intrinsics, dtype=np.float64)
    p0, p1 = track_corners(prev, nxt)
    if len(p0) < MIN_TRACKS:
        return PairMotion(np.eye(4), len(p0), 0, False)
    e, mask = cv2.findEssentialMat(p0, p1, intrinsics, method=method, prob=RANSAC_PROB, threshold=RANSAC_THRESHOLD_PX)
    if e is None or e.shape[1:] != (3,) or e.shape[0] < 3:
        return PairMotion(np.eye(4), len(p0), 0, False)
    # Some estimators return several stacked solutions; the first is the best supported.
    inliers, r, t, _ = cv2.recoverPose(e[:3], p0, p1, intrinsics, mask=mask)
    # recoverPose maps points from camera i to camera i+1 (x₁ = R x₀ + t); the camera's own
    # motion is the inverse.
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -(r.T @ t[:, 0])
    return PairMotion(m, len(p0), int(inliers), inliers >= MIN_TRACKS)


def classical_vo(frames: Sequence[np.ndarray], intrinsics: np.ndarray, gt_poses: np.ndarray) -> tuple[np.ndarray, dict]:
    """Monocular VO over a sequence, the translation scale of each pair from the ground truth.

    Args:
      frames: n grey (H, W) uint8 frames (any sequence: loaded lazily if it is lazy).
      intrinsics: (3, 3) camera matrix.
      gt_poses: (n, 4, 4) ground-truth poses (only their per-pair translation lengths are used).

    Returns:
      ``(poses (n, 4, 4) chained from the identity, info)`` with ``info`` counting failed pairs.
    """
    scales = np.linalg.norm(geometry.relative_motions(gt_poses)[:, :3, 3], axis=1)
    motions, failed, previous = [], 0, np.eye(4)
    frames = iter(frames)
    prev = next(frames)
    for k, nxt in enumerate(frames):
        est = pair_motion(prev, nxt, intrinsics)
        m = est.motion if est.ok else previous.copy()
        failed += not est.ok
        norm = np.linalg.norm(m[:3, 3])
        m[:3, 3] = m[:3, 3] / norm * scales[k] if norm > 0 else 0.0
        motions.append(m)
        previous, prev = m, nxt
    return geometry.chain(np.stack(motions)), {"pairs": len(motions), "failed_pairs": failed}


def classical_vo_files(images: Sequence[str], intrinsics: np.ndarray, gt_poses: np.ndarray) -> tuple[np.ndarray, dict]:
    """:func:`classical_vo` on image files, read one at a time: a worker's call (paths pickle
    cheaply, frames do not)."""
    return classical_vo((kitti.read_image(p) for p in images), intrinsics, gt_poses)


CLASSICAL_FILE = "classical.npz"
"""The classical baseline's result in a sequence's flow-cache folder."""


def classical_key(images: Sequence[str | os.PathLike], intrinsics: np.ndarray, gt_poses: np.ndarray) -> str:
    """What the classical baseline of a sequence depends on, hashed: every setting above, the
    OpenCV version, each frame's size and mtime (as the flow cache's key), the camera matrix and
    the ground truth (which gives each pair's translation length)."""
    record = {
        "opencv": cv2.__version__,
        "corners": [MAX_CORNERS, CORNER_QUALITY, CORNER_DISTANCE],
        "lk": [list(LK_WINDOW), LK_LEVELS, FORWARD_BACKWARD_PX, MIN_TRACKS],
        "essential": [int(ESSENTIAL_METHOD), RANSAC_PROB, RANSAC_THRESHOLD_PX],
        "images": [[st.st_size, st.st_mtime_ns] for st in (os.stat(p) for p in images)],
        "intrinsics": np.asarray(intrinsics, np.float64).tolist(),
        "poses": hashlib.sha256(np.ascontiguousarray(gt_poses, np.float64).tobytes()).hexdigest(),
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def save_classical(path: str | os.PathLike, key: str, poses: np.ndarray, info: dict) -> Path:
    """Write one sequence's :func:`classical_vo` result under ``key`` (atomically)."""
    with atomic.replacing(path, ".npz") as tmp:
        np.savez(tmp, key=np.array(key), poses=np.asarray(poses, np.float64), info=np.array(json.dumps(info)))
    return Path(path)


def load_classical(path: str | os.PathLike, key: str) -> tuple[np.ndarray, dict] | None:
    """The result :func:`save_classical` wrote under ``key``; None if absent, damaged or of another key."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return None
            return np.array(f["poses"]), json.loads(str(f["info"]))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def constant_motion(mean_6dof: np.ndarray, pairs: int) -> np.ndarray:
    """Trajectory of ``pairs`` repetitions of the mean motion: (pairs + 1, 4, 4) poses."""
    step = geometry.se3_from_6dof(np.asarray(mean_6dof, dtype=np.float64))
    return geometry.chain(np.broadcast_to(step, (pairs, 4, 4)).copy())
