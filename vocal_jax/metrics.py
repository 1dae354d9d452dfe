"""Trajectory metrics: KITTI drift exactly as the official devkit computes it, where it is made, ATE and RPE.

KITTI drift (docs/conventions.md §6; the devkit's ``evaluate_odometry.cpp``, reproduced step by step):

1. ``dist[i]``: cumulative length of the *ground-truth* path, ``Σ_{k≤i} ‖t_k − t_{k−1}‖``.
2. Start frames ``0, 10, 20, …`` (every ``step``-th frame); segment lengths 100, 200, …, 800 m.
3. A segment (first, len) ends at the first frame ``i ≥ first`` with ``dist[i] > dist[first] + len``;
   where there is none the segment is skipped (the devkit's ``lastFrameFromSegmentLength = −1``).
4. ``E = inv(inv(P_first)·P_last) · inv(G_first)·G_last`` (P estimate, G ground truth);
   ``t_err = ‖t(E)‖ / len`` and ``r_err = arccos(clip((trace(R(E)) − 1) / 2, −1, 1)) / len``.
5. ``t_rel = 100 · mean(t_err)`` in %, ``r_rel = 100 · mean(r_err)`` in **degrees per 100 m**,
   the mean flat over every segment (of a sequence, or of all sequences for the overall figure).
   The devkit's own ``stats.txt`` holds the same means unscaled: a fraction and radians per metre.
6. Per segment also ``speed = len / (0.1 · (last − first + 1))`` in m/s: the nominal length over
   the segment's frame *count* at KITTI's 10 Hz (so one frame longer than its span). The devkit's
   ``saveErrorPlots`` bins segments by speed with centres 2, 4, …, 24 m/s; a segment belongs to
   every centre with ``|speed − centre| < 2`` (bins overlap: one segment counts in one or two of
   them; none for ≥ 26 m/s); it writes a bin's mean t_err and r_err only with ≥ 3 segments.

No scale, pose or origin alignment is applied: the estimate is compared as it is.

Precision: the devkit keeps distances, per-segment errors and speeds in float32 (poses and
their products in float64). By default (``devkit_float32=True``) this module repeats that
arithmetic, so its figures agree with the devkit's to ~1e-7 relative, its speed bins to ≤ 1.4e-6
(``tools/devkit_check.py``; benchmarks/RESULTS.md). ``devkit_float32=False`` computes the same definition in float64; it
differs from the devkit where rotation errors are small, because the devkit's float32
``acos(cos θ)`` resolves θ ≈ 0.006 rad only to ~0.4 % (r_rel ≈ 0.3 deg/100 m: 4th digit), and
rarely where float32 distance sums over kilometres move a segment's end by one frame.
Means over segments are taken in float64 either way; the devkit sums them in float32, which is
what is left of the difference for bins of 1000s of segments.

Where a drift is made: :func:`with_truth` chains a trajectory again with some of each pair's
six numbers taken from the ground truth (the heading, the forward motion: :data:`DRIFT_SOURCES`),
whose drift ``eval`` reports beside the drift itself.

ATE and RPE come from evo. What is defined on a clip shorter than the devkit's shortest segment
(per-pair errors) is :mod:`vocal_jax.pair_errors`; the feature ranking of paper Table 1 is
:mod:`vocal_jax.ranking`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from vocal_jax import DOF_NAMES, geometry
# Poses beyond it overflow the alignment and drift arithmetic; read_poses refuses them too.
from vocal_jax.data.kitti import MAX_POSE_VALUE

DEVKIT_STEP = 10
"""Start-frame step of the devkit (frames; "every second" at KITTI's 10 Hz)."""
DEVKIT_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
"""Segment lengths of the devkit, metres."""
DEVKIT_SPEEDS: tuple[float, ...] = tuple(float(v) for v in range(2, 25, 2))
"""Speed-bin centres of the devkit's ``saveErrorPlots`` (``for (float speed=2; speed<25; speed+=2)``), m/s."""
DEVKIT_SPEED_HALF_WIDTH = 2.0
"""A segment is in a speed bin when ``|speed − centre| <`` this (m/s); neighbouring bins overlap."""
DEVKIT_MIN_SEGMENTS = 3
"""The devkit writes a per-length or per-speed mean only for a bin of at least this many segments."""
DEVKIT_FRAME_S = 0.1
"""Seconds per frame the devkit assumes for a segment's speed (KITTI's 10 Hz)."""
_PERCENT = 100.0
_PER_100_M = 100.0
# Segment lengths pass through float32 in devkit mode; this matches them back to the nominal ones.
_LENGTH_MATCH_RTOL = 1e-6


@dataclasses.dataclass(frozen=True)
class SegmentErrors:
    """The devkit's per-segment errors, in the devkit's order (start frame, then length).

    Attributes:
      first_frame: (m,) int start frame of each segment.
      last_frame: (m,) int end frame (first frame past start + length along the GT path).
      length: (m,) float segment length, metres.
      t_err: (m,) float translation error per metre (a fraction; ×100 gives %).
      r_err: (m,) float rotation error, radians per metre.
      speed: (m,) float speed, m/s: ``length / (0.1 · (last_frame − first_frame + 1))``, the
        devkit's (module docstring, step 6; float32-rounded in ``devkit_float32`` mode).
    """

    first_frame: np.ndarray
    last_frame: np.ndarray
    length: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return int(self.t_err.shape[0])

    @staticmethod
    def concatenate(parts: Iterable[SegmentErrors]) -> SegmentErrors:
        """All segments of several sequences in one (the overall figure is their flat mean)."""
        parts = list(parts)
        fields = [f.name for f in dataclasses.fields(SegmentErrors)]
        if not parts:
            empty = {"first_frame": np.zeros(0, np.int64), "last_frame": np.zeros(0, np.int64)}
            return SegmentErrors(**{k: empty.get(k, np.zeros(0)) for k in fields})
        return SegmentErrors(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in fields})


def check_pose_pair(gt_poses: np.ndarray, est_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both trajectories as float64 (n, 4, 4), finite, within the arithmetic's range and frame for
    frame; a ValueError in words otherwise."""
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    for name, p in (("gt_poses", gt), ("est_poses", est)):
        if p.ndim != 3 or p.shape[1:] != (4, 4) or p.shape[0] == 0:
            raise ValueError(f"{name} must have shape (n, 4, 4) with n ≥ 1; got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"{name} holds non-finite numbers")
        if np.abs(p).max() > MAX_POSE_VALUE:
            raise ValueError(f"{name} holds numbers beyond ±{MAX_POSE_VALUE:g}, past what the arithmetic (and the devkit) can carry")
    if gt.shape[0] != est.shape[0]:
        raise ValueError(
            f"ground truth has {gt.shape[0]} poses but the estimate has {est.shape[0]}; they must match frame for frame"
        )
    return gt, est


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length along (n, 4, 4) poses: (n,) metres, ``dist[0] = 0``."""
    t = np.asarray(poses, dtype=np.float64)[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(t, axis=0), axis=1))])


def _devkit_distances(poses: np.ndarray) -> np.ndarray:
    """The devkit's float32 ``trajectoryDistances``: float32 steps, summed one by one in float32."""
    d = (poses[:-1, :3, 3] - poses[1:, :3, 3]).astype(np.float32)
    steps = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    return np.concatenate([np.zeros(1, np.float32), np.cumsum(steps, dtype=np.float32)])


def _devkit_float32_errors(err: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The devkit's ``translationError``/``rotationError`` in its float32 arithmetic, per metre."""
    f32 = np.float32
    t = err[:, :3, 3].astype(f32)
    t_err = np.sqrt(t[:, 0] * t[:, 0] + t[:, 1] * t[:, 1] + t[:, 2] * t[:, 2]) / length
    diag = err[:, [0, 1, 2], [0, 1, 2]].astype(f32)
    cos = (0.5 * ((diag[:, 0] + diag[:, 1] + diag[:, 2]).astype(np.float64) - 1.0)).astype(f32)
    r_err = np.arccos(np.clip(cos, f32(-1.0), f32(1.0))) / length
    return t_err.astype(np.float64), r_err.astype(np.float64)


def _segment_speed(first: np.ndarray, last: np.ndarray, length: np.ndarray, *, devkit_float32: bool) -> np.ndarray:
    """Segment speeds, m/s: the devkit's ``len/(0.1*num_frames)`` with ``num_frames = last − first + 1``.

    The devkit holds ``len``, ``num_frames`` and the result in float32; ``0.1`` is a double
    literal, so the product and the quotient are double and only the result is rounded to float.
    """
    num_frames = (last - first + 1).astype(np.float64)
    if devkit_float32:
        num_frames = num_frames.astype(np.float32).astype(np.float64)  # exact below 2**24 frames
        return (length.astype(np.float32).astype(np.float64) / (DEVKIT_FRAME_S * num_frames)).astype(np.float32).astype(np.float64)
    return length.astype(np.float64) / (DEVKIT_FRAME_S * num_frames)


def segment_errors(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    *,
    step: int = DEVKIT_STEP,
    lengths: Sequence[float] = DEVKIT_LENGTHS,
    devkit_float32: bool = True,
) -> SegmentErrors:
    """Per-segment errors of the devkit's ``calcSequenceErrors`` (module docstring, steps 1–4).

    Args:
      gt_poses: (n, 4, 4) ground-truth world-from-camera poses.
      est_poses: (n, 4, 4) estimated poses, frame for frame.
      step: start-frame step (devkit: 10).
      lengths: segment lengths in metres (devkit: 100 … 800).
      devkit_float32: repeat the devkit's float32 arithmetic (distances, the end-frame test and
        the two errors; the default) rather than computing in float64 (module docstring).

    Returns:
      The segments; none (length 0) when the GT path is shorter than every length.

    >>> import numpy as np
    >>> gt = np.tile(np.eye(4), (201, 1, 1)); gt[:, 2, 3] = np.arange(201.0)
    >>> seg = segment_errors(gt, gt, lengths=(100.0,))
    >>> len(seg)   # starts 0, 10, …, 90 reach 100 m
    10
    >>> int(seg.last_frame[0]), round(float(seg.speed[0]), 4)   # 100 m in frames 0…101: 102 frames
    (101, 9.8039)
    """
    gt, est = check_pose_pair(gt_poses, est_poses)
    if int(step) != step or step < 1:
        raise ValueError(f"step must be a positive integer; got {step!r}")
    lengths = np.asarray(lengths, dtype=np.float64).reshape(-1)
    if lengths.size == 0 or not (np.isfinite(lengths).all() and (lengths > 0).all()):
        raise ValueError(f"lengths must be positive metres; got {lengths.tolist()}")
    n = gt.shape[0]
    dist = _devkit_distances(gt) if devkit_float32 else trajectory_distances(gt)
    first = np.repeat(np.arange(0, n, int(step)), lengths.size)
    length = np.tile(lengths.astype(dist.dtype), (n - 1) // int(step) + 1)
    # dist is non-decreasing, so the devkit's linear scan equals a right-sided binary search.
    last = np.searchsorted(dist, dist[first] + length, side="right")
    keep = last < n
    first, last, length = first[keep], last[keep], length[keep]
    # A general inverse, as the devkit's Matrix::inv: pose files keep ~7 digits, so R is only
    # orthonormal to ~1e-7, and [Rᵀ, −Rᵀt] would move small rotation errors in the 4th digit.
    delta_gt = np.linalg.inv(gt[first]) @ gt[last]
    delta_est = np.linalg.inv(est[first]) @ est[last]
    err = np.linalg.inv(delta_est) @ delta_gt
    if devkit_float32:
        t_err, r_err = _devkit_float32_errors(err, length)
    else:
        t_err = np.linalg.norm(err[:, :3, 3], axis=1) / length
        cos = 0.5 * (np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0)
        r_err = np.arccos(np.clip(cos, -1.0, 1.0)) / length
    speed = _segment_speed(first, last, length, devkit_float32=devkit_float32)
    return SegmentErrors(first_frame=first.astype(np.int64), last_frame=last.astype(np.int64), length=length.astype(np.float64),
                         t_err=t_err, r_err=r_err, speed=speed)


def _figures(seg: SegmentErrors, mask: np.ndarray) -> dict[str, float | int]:
    count = int(mask.sum())
    if count == 0:
        return {"t_rel": math.nan, "r_rel": math.nan, "segments": 0}
    return {
        "t_rel": float(_PERCENT * seg.t_err[mask].mean()),
        "r_rel": float(_PER_100_M * np.degrees(seg.r_err[mask].mean())),
        "segments": count,
    }


def drift_summary(
    segments: SegmentErrors | Iterable[SegmentErrors],
    *,
    lengths: Sequence[float] = DEVKIT_LENGTHS,
    speeds: Sequence[float] = DEVKIT_SPEEDS,
) -> dict:
    """Drift figures of one sequence's segments, or of several sequences' pooled flat.

    Args:
      segments: one :class:`SegmentErrors` or several (e.g. every test sequence, for "all").
      lengths: the lengths to report per length.
      speeds: the speed-bin centres (m/s) to report per speed; each bin holds the segments with
        ``|speed − centre| < 2`` (module docstring, step 6).

    Returns:
      ``{"t_rel": %, "r_rel": deg/100 m, "segments": m, "per_length": {"100": {...}, …},
      "per_speed": {"2": {...}, …, "24": {...}}}``, plain Python. With no segment the figures
      are NaN and ``segments`` is 0. ``per_length`` holds the same three keys for each length
      (the drift-vs-length plot) and ``per_speed`` for each speed bin, keyed by its centre in
      m/s (the drift-vs-speed plot). Every bin is kept; the devkit's own files and plots drop a
      bin with fewer than 3 segments (:data:`DEVKIT_MIN_SEGMENTS`).

    >>> import numpy as np
    >>> gt = np.tile(np.eye(4), (301, 1, 1)); gt[:, 2, 3] = np.arange(301.0)   # 10 m/s
    >>> est = gt.copy(); est[:, 2, 3] *= 1.1
    >>> s = drift_summary([segment_errors(gt, est), segment_errors(gt, gt)])
    >>> s["segments"], s["per_length"]["200"]["segments"], s["per_length"]["300"]["segments"]
    (60, 20, 0)
    >>> {k: v["segments"] for k, v in s["per_speed"].items() if v["segments"]}   # 9.80 and 9.90 m/s
    {'8': 60, '10': 60}
    """
    seg = segments if isinstance(segments, SegmentErrors) else SegmentErrors.concatenate(segments)
    out: dict = _figures(seg, np.ones(len(seg), dtype=bool))
    out["per_length"] = {
        f"{float(length):g}": _figures(seg, np.isclose(seg.length, length, rtol=_LENGTH_MATCH_RTOL, atol=0.0))
        for length in lengths
    }
    # The devkit tests fabs(float speed − float centre) < 2.0. The float32 difference is exact
    # wherever it is near 2 (for any speed above 1e-7 m/s), so the float64 test here agrees.
    out["per_speed"] = {
        f"{float(centre):g}": _figures(seg, np.abs(seg.speed - float(centre)) < DEVKIT_SPEED_HALF_WIDTH)
        for centre in speeds
    }
    return out


def kitti_drift(gt_poses: np.ndarray, est_poses: np.ndarray, **options: Any) -> dict:
    """KITTI t_rel (%) and r_rel (deg/100 m) of one sequence, as the official devkit.

    Args:
      gt_poses: (n, 4, 4) ground-truth poses.
      est_poses: (n, 4, 4) estimated poses, same n.
      **options: ``step``, ``lengths`` and ``devkit_float32``, as in :func:`segment_errors`.

    Returns:
      See :func:`drift_summary`; NaN figures with ``segments = 0`` for a path shorter than
      the shortest length.

    Raises:
      ValueError: on bad shapes or differing pose counts.

    >>> import numpy as np
    >>> gt = np.tile(np.eye(4), (301, 1, 1)); gt[:, 2, 3] = np.arange(301.0)
    >>> est = gt.copy(); est[:, 2, 3] *= 1.1          # a pure 10 % scale error
    >>> d = kitti_drift(gt, est, lengths=(100.0,))
    >>> round(d["t_rel"], 5), d["r_rel"], d["segments"]
    (10.1, 0.0, 20)

    10.1 %, not 10 %: a segment ends at the first frame *past* start + 100 m (here 101 m on),
    and the devkit divides the error by the nominal length.
    """
    seg = segment_errors(gt_poses, est_poses, **options)
    return drift_summary(seg, lengths=options.get("lengths", DEVKIT_LENGTHS))


DRIFT_SOURCES: dict[str, tuple[str, ...]] = {
    "true heading": ("pitch",),
    "true forward": ("z",),
    "true heading and forward": ("pitch", "z"),
}
"""Where a drift is made: the DoFs that :func:`with_truth` takes from the ground truth, by name."""


def with_truth(gt_poses: np.ndarray, est_poses: np.ndarray, dofs: Sequence[str]) -> np.ndarray:
    """The estimated trajectory re-chained with ``dofs`` of every pair's motion taken from the truth.

    A drift that falls to a few per cent with the true heading (``pitch``, docs/conventions.md
    §2) was a heading problem; one that falls with the true forward motion (``z``), a speed one.

    Args:
      gt_poses, est_poses: (n, 4, 4) world-from-camera poses, frame for frame.
      dofs: names of ``vocal_jax.DOF_NAMES``.

    Returns:
      (n, 4, 4) poses chained from the identity.

    Raises:
      ValueError: on poses :func:`check_pose_pair` refuses, or a name that is not a DoF's.

    >>> gt = np.tile(np.eye(4), (4, 1, 1)); gt[:, 2, 3] = np.arange(4.0)
    >>> est = gt.copy(); est[:, 2, 3] *= 2                  # twice the speed
    >>> with_truth(gt, est, ("z",))[:, 2, 3].tolist()
    [0.0, 1.0, 2.0, 3.0]
    """
    gt_poses, est_poses = check_pose_pair(gt_poses, est_poses)
    unknown = [d for d in dofs if d not in DOF_NAMES]
    if unknown:
        raise ValueError(f"with_truth: {unknown} are not DoF names; the six are {list(DOF_NAMES)}")
    est6, gt6 = geometry.relative_6dof(est_poses), geometry.relative_6dof(gt_poses)
    idx = [DOF_NAMES.index(d) for d in dofs]
    est6[:, idx] = gt6[:, idx]
    return geometry.chain(geometry.se3_from_6dof(est6))


def read_pose_pair(gt_path: str | os.PathLike, est_path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a ground-truth and an estimated KITTI pose file (12 or 13 columns) that must pair up.

    Raises:
      KittiFormatError: (a ValueError) naming both files when their pose counts differ, or
        naming the file and line of a malformed one.
    """
    from vocal_jax.data.kitti import KittiFormatError, read_poses

    gt, est = read_poses(gt_path), read_poses(est_path)
    if gt.shape[0] != est.shape[0]:
        raise KittiFormatError(
            f"pose count mismatch: ground truth {os.fspath(gt_path)} has {gt.shape[0]} poses, "
            f"estimate {os.fspath(est_path)} has {est.shape[0]}; KITTI evaluation pairs them frame for frame"
        )
    return gt, est


def _evo_paths(gt_poses: np.ndarray, est_poses: np.ndarray):
    from evo.core.trajectory import PosePath3D

    gt, est = check_pose_pair(gt_poses, est_poses)
    return PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))


def absolute_trajectory_error(gt_poses: np.ndarray, est_poses: np.ndarray) -> dict[str, float]:
    """ATE: RMSE of the position error (m) after a best-fit alignment (evo, Umeyama).

    ``se3`` is the headline figure (rotation + translation alignment only, metric scale kept).
    ``sim3`` also fits a scale (reported with it as ``sim3_scale``); it forgives scale drift
    and is never a substitute for ``se3``. KITTI drift (:func:`kitti_drift`) aligns nothing.

    Args:
      gt_poses: (n, 4, 4) ground truth; est_poses: (n, 4, 4) estimate.

    Raises:
      ValueError: when the positions are collinear (a straight path), where the alignment's
        rotation about the line is not determined.

    >>> import numpy as np
    >>> gt = np.tile(np.eye(4), (5, 1, 1)); gt[:, 0, 3] = np.arange(5.0); gt[:, 2, 3] = np.arange(5.0) ** 2
    >>> est = gt.copy(); est[:, :3, 3] += 2.0
    >>> round(absolute_trajectory_error(gt, est)["se3"], 9)
    0.0
    """
    from evo.core.geometry import GeometryException
    from evo.core.metrics import APE, PoseRelation, StatisticsType

    out: dict[str, float] = {}
    for key, with_scale in (("se3", False), ("sim3", True)):
        ref, est = _evo_paths(gt_poses, est_poses)
        try:
            _, _, scale = est.align(ref, correct_scale=with_scale)
        except GeometryException as e:
            raise ValueError(f"ATE needs positions that span a plane, not a line or a point ({e})") from None
        ape = APE(PoseRelation.translation_part)
        ape.process_data((ref, est))
        out[key] = float(ape.get_statistic(StatisticsType.rmse))
        if with_scale:
            out["sim3_scale"] = float(scale)
    return out


def relative_pose_error(gt_poses: np.ndarray, est_poses: np.ndarray, *, delta: int = 1) -> dict:
    """RPE over frame pairs (i, i + delta) (evo, no alignment: relative motions need none).

    Returns:
      ``{"delta_frames": delta, "trans_m": {"mean", "rmse"}, "rot_deg": {"mean", "rmse"}}``.
    """
    from evo.core.metrics import RPE, PoseRelation, StatisticsType, Unit

    out: dict = {"delta_frames": int(delta)}
    for key, relation in (("trans_m", PoseRelation.translation_part), ("rot_deg", PoseRelation.rotation_angle_deg)):
        ref, est = _evo_paths(gt_poses, est_poses)
        rpe = RPE(relation, delta=int(delta), delta_unit=Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        out[key] = {s: float(rpe.get_statistic(getattr(StatisticsType, s))) for s in ("mean", "rmse")}
    return out
