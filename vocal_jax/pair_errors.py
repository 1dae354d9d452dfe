"""Per-pair errors: what is defined on a clip of any length (docs/conventions.md §12).

KITTI's drift needs 100 m of path at least (:mod:`vocal_jax.metrics`); a real clip of 50 frames
has none. Each frame pair's relative motion is compared with the ground truth's instead: the
forward motion (relative error and ratio), the rotation angle, the heading (pitch: the turn
about the camera's vertical axis, docs/conventions.md §2) and the path length, over all pairs
and in bins of the true turn rate (:func:`by_turn`). Nothing is aligned: the model predicts
metric motion.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

import numpy as np

from vocal_jax import geometry, metrics

_PERCENT = 100.0


MIN_FORWARD_M = 0.1
"""Pairs whose true forward motion is below this (1 m/s at 10 Hz) have no relative speed error."""
TURN_EDGES_DEG = (0.5, 1.5)
"""Edges (degrees of heading change a pair) of the turn-rate bins of :func:`by_turn`: driving
straight, bending, turning sharply (a KITTI on-ramp turns 2.5° a frame at 10 Hz)."""


@dataclasses.dataclass(frozen=True)
class PairErrors:
    """Errors of each frame pair's relative motion (docs/conventions.md §12).

    Attributes:
      forward_true, forward_est: (m,) forward motion ``z`` of each pair, metres (the camera's
        z axis: a car's forward speed times the frame interval).
      length_true, length_est: (m,) translation length ``‖t‖`` of each pair, metres.
      rotation_deg: (m,) angle of ``inv(R_true) · R_est``, degrees.
      heading_deg: (m,) ``|pitch_est − pitch_true|``, degrees (pitch turns about the camera's
        vertical axis: the car's heading change).
      turn_deg: (m,) ``|pitch_true|``, degrees: how fast the car truly turns in that pair.
    """

    forward_true: np.ndarray
    forward_est: np.ndarray
    length_true: np.ndarray
    length_est: np.ndarray
    rotation_deg: np.ndarray
    heading_deg: np.ndarray
    turn_deg: np.ndarray

    def __len__(self) -> int:
        return int(self.forward_true.shape[0])

    @staticmethod
    def concatenate(parts: Iterable[PairErrors]) -> PairErrors:
        """The pairs of several sequences in one."""
        fields = [f.name for f in dataclasses.fields(PairErrors)]
        parts = list(parts)
        return PairErrors(**{k: np.concatenate([getattr(p, k) for p in parts]) if parts else np.zeros(0) for k in fields})

    def select(self, keep: np.ndarray) -> PairErrors:
        """The pairs where the (m,) boolean ``keep`` is true."""
        return PairErrors(**{f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(PairErrors)})


def pair_errors(gt_poses: np.ndarray, est_poses: np.ndarray) -> PairErrors:
    """Per-pair errors of an estimated trajectory against the ground truth (no alignment).

    Args:
      gt_poses, est_poses: (n, 4, 4) world-from-camera poses, frame for frame.

    Returns:
      :class:`PairErrors` of the n − 1 consecutive pairs.

    >>> import numpy as np
    >>> from vocal_jax import geometry, metrics
    >>> gt = geometry.chain(geometry.se3_from_6dof(np.tile([0, 0, 1.0, 0, 0.01, 0], (4, 1))))
    >>> est = geometry.chain(geometry.se3_from_6dof(np.tile([0, 0, 0.9, 0, 0.01, 0], (4, 1))))
    >>> e = pair_errors(gt, est)
    >>> np.round(e.forward_est / e.forward_true, 3).tolist(), np.round(e.heading_deg, 6).tolist()
    ([0.9, 0.9, 0.9, 0.9], [0.0, 0.0, 0.0, 0.0])
    """
    gt, est = metrics.check_pose_pair(gt_poses, est_poses)
    if gt.shape[0] < 2:
        raise ValueError(f"poses must have shape (n, 4, 4) with n ≥ 2 (one pair at least); got {gt.shape}")
    g, p = geometry.relative_motions(gt), geometry.relative_motions(est)
    g6, p6 = geometry.sixdof_from_se3(g), geometry.sixdof_from_se3(p)
    rotation = geometry.rotation_angle(np.swapaxes(g[:, :3, :3], -1, -2) @ p[:, :3, :3])
    return PairErrors(
        forward_true=g6[:, 2], forward_est=p6[:, 2],
        length_true=np.linalg.norm(g[:, :3, 3], axis=1), length_est=np.linalg.norm(p[:, :3, 3], axis=1),
        rotation_deg=np.degrees(rotation),
        heading_deg=np.degrees(np.abs(p6[:, 4] - g6[:, 4])),
        turn_deg=np.degrees(np.abs(g6[:, 4])),
    )


def pair_summary(errors: PairErrors | Iterable[PairErrors], *, min_forward: float = MIN_FORWARD_M) -> dict[str, float | int]:
    """Medians (and means) of per-pair errors, over one sequence or the pairs of several.

    Args:
      errors: one :class:`PairErrors` or several (pooled pair by pair).
      min_forward: pairs whose true forward motion is below this (metres) are left out of the
        forward-speed figures (a relative error of a standing car is undefined).

    Returns:
      ``pairs``; ``speed_pairs`` (those with a forward-speed figure); ``forward_error_pct``
      (median ``|z_est − z_true| / |z_true|``, %) and its mean ``forward_error_pct_mean``;
      ``speed_ratio`` (median ``z_est / z_true``); ``path_ratio`` (``Σ‖t_est‖ / Σ‖t_true‖``);
      ``rotation_deg`` and ``heading_deg`` (medians, degrees) and their means; NaN where no
      pair qualifies.
    """
    e = errors if isinstance(errors, PairErrors) else PairErrors.concatenate(errors)
    moving = np.abs(e.forward_true) >= min_forward
    rel = np.abs(e.forward_est[moving] - e.forward_true[moving]) / np.abs(e.forward_true[moving])
    ratio = e.forward_est[moving] / e.forward_true[moving]

    def stat(f, x: np.ndarray) -> float:
        return float(f(x)) if x.size else math.nan

    path = float(e.length_true.sum())
    return {
        "pairs": len(e),
        "speed_pairs": int(moving.sum()),
        "forward_error_pct": _PERCENT * stat(np.median, rel),
        "forward_error_pct_mean": _PERCENT * stat(np.mean, rel),
        "speed_ratio": stat(np.median, ratio),
        "path_ratio": float(e.length_est.sum()) / path if path > 0 else math.nan,
        "rotation_deg": stat(np.median, e.rotation_deg),
        "rotation_deg_mean": stat(np.mean, e.rotation_deg),
        "heading_deg": stat(np.median, e.heading_deg),
        "heading_deg_mean": stat(np.mean, e.heading_deg),
    }


def by_turn(errors: PairErrors | Iterable[PairErrors], *, edges: tuple[float, ...] = TURN_EDGES_DEG) -> dict[str, dict[str, float | int]]:
    """:func:`pair_summary` of the pairs in each bin of true turn rate (``turn_deg``).

    A clip's error is only comparable with another's at the same turn rate: the heading error
    of a model grows with how fast the car turns, and a short real clip may do nothing but turn.

    Args:
      errors: one :class:`PairErrors` or several (pooled pair by pair).
      edges: increasing bin edges (degrees a pair); bins are ``[0, e0)``, ``[e0, e1)``, …, ``[e_last, ∞)``.

    Returns:
      ``{label: pair_summary}`` for the bins that hold a pair, in increasing order; labels are
      ``"0–0.5°"``, ``"0.5–1.5°"``, ``"≥1.5°"`` for the default edges.

    >>> import math
    >>> import numpy as np
    >>> from vocal_jax import geometry
    >>> rows = [[0, 0, 1.0, 0, math.radians(a), 0] for a in (0.1, 0.2, 2.0)]
    >>> gt = geometry.chain(geometry.se3_from_6dof(np.array(rows)))
    >>> {k: v["pairs"] for k, v in by_turn(pair_errors(gt, gt)).items()}
    {'0–0.5°': 2, '≥1.5°': 1}
    """
    e = errors if isinstance(errors, PairErrors) else PairErrors.concatenate(errors)
    bounds = [0.0, *edges, math.inf]
    out: dict[str, dict[str, float | int]] = {}
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        keep = (e.turn_deg >= lo) & (e.turn_deg < hi)
        if keep.any():
            out[f"{lo:g}–{hi:g}°" if math.isfinite(hi) else f"≥{lo:g}°"] = pair_summary(e.select(keep))
    return out
