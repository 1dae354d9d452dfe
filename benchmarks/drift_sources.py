"""Where a run's KITTI drift is made: its trajectories re-chained with some DoFs taken from the truth.

For each test sequence of a run (its ``eval/poses/NN.txt`` against the ground truth), the
per-pair six numbers (x, y, z, roll, pitch, yaw; docs/conventions.md §2) are re-chained with
one group of them replaced by the ground truth's, and the devkit's t_rel / r_rel recomputed
over all sequences' segments pooled (docs/conventions.md §12). A drift that falls to a few
per cent when the heading (pitch) is the truth's is a heading problem; one that falls when the
forward motion (z) is, a speed problem. Nothing is retrained: this reads the files ``eval``
wrote.

Example::

    vocal-jax eval runs/synthetic
    python benchmarks/drift_sources.py runs/synthetic
    python benchmarks/drift_sources.py runs/sweep/seed_0 runs/sweep/seed_1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from benchmarks import harness  # noqa: E402
from vocal_jax import DOF_NAMES, geometry, metrics  # noqa: E402

# Each variant: the DoFs whose prediction is replaced by the ground truth's.
VARIANTS: dict[str, tuple[str, ...]] = {
    "as predicted": (),
    "true heading (pitch)": ("pitch",),
    "true forward (z)": ("z",),
    "true heading and forward": ("pitch", "z"),
    "true rotation": ("roll", "pitch", "yaw"),
    "true translation": ("x", "y", "z"),
}


def with_truth(gt_poses: np.ndarray, est_poses: np.ndarray, dofs: Sequence[str]) -> np.ndarray:
    """The estimated trajectory re-chained with ``dofs`` of each pair's motion taken from the truth.

    Args:
      gt_poses, est_poses: (n, 4, 4) world-from-camera poses, frame for frame.
      dofs: names from ``DOF_NAMES``.

    Returns:
      (n, 4, 4) poses starting at the identity.

    >>> gt = np.tile(np.eye(4), (4, 1, 1)); gt[:, 2, 3] = np.arange(4.0)
    >>> est = gt.copy(); est[:, 2, 3] *= 2
    >>> with_truth(gt, est, ("z",))[:, 2, 3].tolist()
    [0.0, 1.0, 2.0, 3.0]
    """
    est6, gt6 = geometry.relative_6dof(est_poses), geometry.relative_6dof(gt_poses)
    idx = [DOF_NAMES.index(d) for d in dofs]
    est6[:, idx] = gt6[:, idx]
    return geometry.chain(np.stack([geometry.se3_from_6dof(v) for v in est6]))


def run_sources(run: Path, data: Path, sequences: Sequence[str]) -> dict[str, Any]:
    """Pooled and per-sequence drift of every variant for one run."""
    segments: dict[str, dict[str, metrics.SegmentErrors]] = {v: {} for v in VARIANTS}
    for name in sequences:
        gt, est = metrics.read_pose_pair(data / "poses" / f"{name}.txt", run / "eval" / "poses" / f"{name}.txt")
        for variant, dofs in VARIANTS.items():
            segments[variant][name] = metrics.segment_errors(gt, with_truth(gt, est, dofs))
    rows = []
    for variant, per_seq in segments.items():
        pooled = metrics.drift_summary(list(per_seq.values()))
        rows.append({"variant": variant, "t_rel": pooled["t_rel"], "r_rel": pooled["r_rel"],
                     **{f"t_rel_{n}": metrics.drift_summary(s)["t_rel"] for n, s in per_seq.items()}})
    return {"run": str(run), "data": str(data), "sequences": list(sequences), "rows": rows}


def _run_config(run: Path) -> dict[str, Any]:
    try:
        return json.loads((run / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"drift_sources: {run / 'config.json'}: cannot read the run's config ({e})") from None


def run(args: argparse.Namespace) -> dict[str, Any]:
    out = []
    for folder in args.runs:
        c = _run_config(folder)
        data = args.data or Path(c["data"]["root"])
        sequences = args.sequences or list(c["data"]["test_sequences"])
        missing = [n for n in sequences if not (folder / "eval" / "poses" / f"{n}.txt").is_file()]
        if missing:
            raise SystemExit(f"drift_sources: {folder / 'eval' / 'poses'}: no poses for {missing} (run `vocal-jax eval {folder}` first)")
        out.append(run_sources(folder, data, sequences))
    return {"runs": out}


def report(payload: dict[str, Any]) -> str:
    parts = []
    for r in payload["runs"]:
        cols = [("variant", "variant", "s"), ("t_rel", "t_rel %", ".2f"), ("r_rel", "r_rel deg/100 m", ".2f")]
        cols += [(f"t_rel_{n}", f"t_rel {n}", ".1f") for n in r["sequences"]]
        parts.append(f"{r['run']} (sequences {' '.join(r['sequences'])} of {r['data']})\n" + harness.format_table(r["rows"], cols))
    return "\n\n".join(parts)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("runs", type=Path, nargs="+", help="run folders with eval/poses (from `vocal-jax eval RUN`)")
    p.add_argument("--data", type=Path, default=None, help="KITTI-layout root with the ground truth (default: the run's data.root)")
    p.add_argument("--sequences", nargs="+", default=None, help="default: the run's test sequences")
    return harness.main(p, run, report, argv, packages=("numpy",))


if __name__ == "__main__":
    main()
