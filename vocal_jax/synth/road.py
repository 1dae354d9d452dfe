"""The road a synthetic world is built along: the levelled frame and stations along the path.

A camera path is levelled first (the world rotated so that the cameras' mean "down" is +y), so
replayed trajectories whose first camera is tilted still get level ground. Stations every
``STATION_STEP`` m of horizontal arc length carry the path's position, tangent, right vector,
curvature and ground height; they run on ``PATH_EXTENSION`` m straight beyond both ends of the
path, so the end frames look down a street. The scene (:mod:`vocal_jax.synth.scene`) places
facades and objects from the stations (in straight pieces, :func:`chords`, cut where an offset
line folds over, :func:`unfolded_runs`), and the traffic (:mod:`vocal_jax.synth.traffic`) drives
along them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

CAMERA_HEIGHT = 1.65
"""Height (m) of the camera above the ground, as on KITTI's car."""
PATH_STEP = 0.25
"""Spacing (m) of the densified path used for the clearance checks."""
STATION_STEP = 1.0
"""Arc-length spacing (m) of the path stations that facades and objects are placed from."""
PATH_EXTENSION = 120.0
"""The stations run on this far (m) straight beyond both ends of the path."""
FOLD_MIN = 0.3
"""A line offset from the path is cut where it shrinks below this share of the path's length
(the inner side of tight turns, where it folds over)."""


@dataclasses.dataclass(frozen=True)
class Road:
    """A camera path in its levelled frame.

    Attributes:
      level: (3, 3) rotation L taking world to levelled coordinates (X_l = L X_w).
      poses: (n, 4, 4) the path's poses in levelled coordinates.
      path: (m, 3) the camera centres densified to ``PATH_STEP`` (levelled).
      stations: pos (k, 3), tangent and right (k, 3), curvature (k,), s (k,) arc length,
        ground (k,) ground height (levelled y); see :func:`road`.
      frame_s: (n,) arc length of each camera along the stations.
    """

    level: np.ndarray
    poses: np.ndarray
    path: np.ndarray
    stations: dict[str, np.ndarray]
    frame_s: np.ndarray

    def at(self, s: np.ndarray) -> dict[str, np.ndarray]:
        """Stations interpolated at arc lengths ``s`` (any shape (...)): pos, tangent, right
        (..., 3) and ground (...); beyond the ends, the end station's values."""
        s = np.asarray(s, dtype=np.float64)
        st = self.stations
        out = {key: np.stack([np.interp(s, st["s"], st[key][:, j]) for j in range(3)], axis=-1) for key in ("pos", "tangent", "right")}
        for key in ("tangent", "right"):
            out[key] /= np.linalg.norm(out[key], axis=-1, keepdims=True)
        out["ground"] = np.interp(s, st["s"], st["ground"])
        return out


def road(poses: np.ndarray) -> Road:
    """The levelled road along a camera path.

    Args:
      poses: (n, 4, 4) world-from-camera poses (checked by :func:`check_poses`).

    >>> from vocal_jax.synth.paths import car_path
    >>> r = road(car_path(30, seed=0))
    >>> bool(r.frame_s[0] == PATH_EXTENSION and (np.diff(r.frame_s) >= 0).all())
    True
    """
    poses = check_poses(poses)
    level = _level_rotation(poses)
    level_poses = poses.copy()
    level_poses[:, :3, :3] = level @ poses[:, :3, :3]
    level_poses[:, :3, 3] = poses[:, :3, 3] @ level.T
    steps = np.linalg.norm(np.diff(level_poses[:, :3, 3][:, [0, 2]], axis=0), axis=1)
    # The stations run PATH_EXTENSION (horizontal metres) behind the first camera, then through
    # every moving camera, so a camera's arc length is that plus its horizontal distance travelled.
    frame_s = PATH_EXTENSION + np.concatenate([[0.0], np.cumsum(np.where(steps > 1e-6, steps, 0.0))])
    return Road(level, level_poses, _densify(level_poses[:, :3, 3], PATH_STEP), _stations(level_poses), frame_s)


def _level_rotation(poses: np.ndarray) -> np.ndarray:
    """(3, 3) rotation L taking world to levelled coordinates, where the mean camera y is +y."""
    down = poses[:, :3, 1].mean(axis=0)
    down /= np.linalg.norm(down)
    axis, cos = np.cross(down, [0.0, 1.0, 0.0]), down[1]
    if cos < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + skew + skew @ skew / (1.0 + cos)  # Rodrigues: the shortest rotation


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    """(m, 3) points along the polyline through ``points`` (n, 3), at most ``step`` apart."""
    seg = np.diff(points, axis=0)
    counts = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step).astype(int), 1)
    t = np.concatenate([np.arange(c) / c for c in counts]) if len(seg) else np.zeros(0)
    start = np.repeat(np.arange(len(seg)), counts)
    return np.concatenate([points[start] + t[:, None] * seg[start], points[-1:]])


def _heading_of(rotation: np.ndarray) -> np.ndarray:
    """A camera's forward axis projected on the levelled horizontal plane, unit length."""
    fwd = rotation[:, 2] * [1.0, 0.0, 1.0]
    norm = np.linalg.norm(fwd)
    return fwd / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


def _stations(level_poses: np.ndarray) -> dict[str, np.ndarray]:
    """Points every ``STATION_STEP`` m of horizontal arc length along a levelled path, which
    runs on ``PATH_EXTENSION`` m straight ahead of the last camera and behind the first, so that
    the end frames look down a street rather than into the void.

    Returns:
      pos (m, 3), tangent and right (m, 3) horizontal unit vectors, curvature (m,) 1/m
      (positive turning right), s (m,) arc length, ground (m,) ground height (levelled y).
    """
    pos = level_poses[:, :3, 3]
    moving = np.concatenate([[True], np.linalg.norm(np.diff(pos[:, [0, 2]], axis=0), axis=1) > 1e-6])
    head, tail = _heading_of(level_poses[0, :3, :3]), _heading_of(level_poses[-1, :3, :3])
    line = np.concatenate([pos[:1] - PATH_EXTENSION * head, pos[moving], pos[-1:] + PATH_EXTENSION * tail])
    s_line = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, [0, 2]], axis=0), axis=1))])
    grid = np.arange(0.0, s_line[-1] + 1e-9, STATION_STEP)
    pts = np.stack([np.interp(grid, s_line, line[:, j]) for j in range(3)], axis=1)
    span = 3  # stations each side for a smooth tangent
    idx = np.arange(len(grid))
    chord = pts[np.minimum(idx + span, len(grid) - 1)] - pts[np.maximum(idx - span, 0)]
    chord[:, 1] = 0.0
    tangent = chord / np.linalg.norm(chord, axis=1, keepdims=True)
    heading = np.unwrap(np.arctan2(tangent[:, 0], tangent[:, 2]))
    curvature = np.gradient(heading, STATION_STEP)
    right = np.stack([tangent[:, 2], np.zeros(len(grid)), -tangent[:, 0]], axis=1)
    return {"pos": pts, "tangent": tangent, "right": right, "curvature": curvature, "s": grid, "ground": pts[:, 1] + CAMERA_HEIGHT}


def unfolded_runs(ok: np.ndarray) -> list[np.ndarray]:
    """Index runs, at least two long, of consecutive stations where ``ok`` (an offset line does
    not fold over, as on the inner side of a tight turn)."""
    runs = np.split(np.arange(len(ok)), np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1)
    return [run for run in runs if len(run) >= 2 and ok[run[0]]]


def chords(q: np.ndarray, tol: float, longest: float) -> list[tuple[int, int]]:
    """Greedy straight pieces (index pairs) of a polyline (n, 2 or 3): each deviates at most
    ``tol`` (m) from the points it skips and is at most ``longest`` (m) long."""
    out, a = [], 0
    while a < len(q) - 1:
        b = a + 1
        while b + 1 < len(q):
            chord = q[b + 1] - q[a]
            length = np.linalg.norm(chord)
            off = q[a + 1 : b + 1] - q[a]
            dev = np.linalg.norm(off - np.outer(off @ chord / length**2, chord), axis=1).max()
            if length > longest or dev > tol:
                break
            b += 1
        out.append((a, b))
        a = b
    return out


def check_poses(poses: np.ndarray) -> np.ndarray:
    """The poses as (n, 4, 4) float64, checked to be finite rigid transforms.

    Raises:
      ValueError: naming the first bad pose and what is wrong with it.

    >>> check_poses([np.eye(4)]).shape
    (1, 4, 4)
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses must have shape (n, 4, 4) with n >= 1; got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError(f"pose {int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])} has non-finite entries")
    err = np.abs(np.swapaxes(poses[:, :3, :3], 1, 2) @ poses[:, :3, :3] - np.eye(3)).max(axis=(1, 2))
    if err.max() > 1e-4:
        raise ValueError(f"pose {int(err.argmax())} has no rotation matrix (|RᵀR − I| = {err.max():.2g})")
    return poses
