"""Check ``vocal_jax.metrics.kitti_drift`` against the official KITTI odometry devkit's output.

The devkit (C++, ``evaluate_odometry.cpp``) and the KITTI ground truth are not part of this
repository and no script here builds them; benchmarks/RESULTS.md ("KITTI devkit agreement")
says how they were obtained, built and run. This script does the two reproducible halves:

``perturb``  writes estimates: the ground-truth relative motions, chained again from the first
             pose with a scale error, a constant heading-rate bias and seeded rotation and
             translation noise. Output: ``OUT/data/NN.txt``, the devkit's result layout.
``synth``    writes a long, car-like ground-truth path (to reach the 400–800 m segments).
``compare``  reads what the devkit wrote into a result folder (``errors/NN.txt`` per segment,
             ``plot_error/NN_tl.txt``/``NN_rl.txt`` per length and ``NN_ts.txt``/``NN_rs.txt``
             per speed bin, the same four ``avg_*.txt`` and ``stats.txt`` over all the sequences
             of the run) and prints it beside our figures with relative differences.

The devkit saves fractions and rad/m; ours are % and deg/100 m, so its figures are scaled by 100
and 100·180/π before comparing. Ours are computed twice: in float64 (the default of
``kitti_drift``) and with ``devkit_float32=True`` (the devkit's float32 arithmetic). The devkit
writes a length or speed bin only with at least 3 segments; the bins it wrote must be exactly
ours with at least 3 (a difference counts as relative difference 1). Exit status 1 when a
``devkit_float32`` figure differs by more than ``--rtol``.

Example::

    python tools/devkit_check.py perturb --gt-poses GT --seqs 04 --out RUN --scale 1.02
    ./evaluate_odometry GT RUN 4          # the devkit, built by hand outside the repository
    python tools/devkit_check.py compare --gt-poses GT --results RUN --seqs 04
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vocal_jax import geometry, metrics
from vocal_jax.data import kitti

_RAD_PER_M_TO_DEG_PER_100M = 100.0 * 180.0 / math.pi
_FRACTION_TO_PERCENT = 100.0
# KITTI's camera y axis points down, so a rotation about y is the car's heading change.
_HEADING_AXIS = np.array([0.0, 1.0, 0.0])
SYNTH_HZ = 10.0
"""Frame rate of the synthetic path (KITTI's)."""


def perturb(gt: np.ndarray, *, scale: float, heading_bias_deg: float, rot_sigma_deg: float, trans_sigma_m: float, seed: int) -> np.ndarray:
    """(n, 4, 4) estimate: GT relative motions with a scale error, heading bias and noise per frame."""
    rng = np.random.default_rng(seed)
    rel = geometry.relative_motions(gt)
    m = rel.shape[0]
    noise = Rotation.from_rotvec(np.radians(rot_sigma_deg) * rng.normal(size=(m, 3)) + np.radians(heading_bias_deg) * _HEADING_AXIS)
    out = rel.copy()
    # GT rotations carry 7 digits; re-orthonormalise each step so 1000s of products stay in SO(3).
    out[:, :3, :3] = (Rotation.from_matrix(rel[:, :3, :3]) * noise).as_matrix()
    out[:, :3, 3] = scale * rel[:, :3, 3] + trans_sigma_m * rng.normal(size=(m, 3))
    return gt[0] @ geometry.chain(out)


def synth_path(frames: int, *, seed: int) -> np.ndarray:
    """(frames, 4, 4) car-like path: 6–14 m/s, smoothly varying turns, small pitch and roll."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames - 1) / SYNTH_HZ

    def smooth(sigma: float, width: int) -> np.ndarray:
        kernel = np.hanning(width) / np.hanning(width).sum()
        return sigma * np.convolve(rng.normal(size=frames - 1 + width), kernel, mode="same")[width // 2 : width // 2 + frames - 1]

    rel = np.zeros((frames - 1, 6))
    rel[:, 2] = (10.0 + 4.0 * np.sin(2 * np.pi * t / 90.0)) / SYNTH_HZ  # forward, m per frame
    rel[:, 4] = smooth(0.08, 80)  # heading change (about camera y), rad per frame
    rel[:, 3] = smooth(0.004, 40)  # pitch of the car (about camera x)
    rel[:, 5] = smooth(0.002, 40)  # roll (about camera z)
    return geometry.chain(geometry.se3_from_6dof(rel))


def _read_segments(path: Path) -> np.ndarray:
    """The devkit's errors/NN.txt: rows first_frame, r_err (rad/m), t_err, len, speed."""
    rows = np.loadtxt(path, ndmin=2)
    if rows.size and rows.shape[1] != 5:
        raise ValueError(f"{path}: expected 5 columns (first_frame r_err t_err len speed), got {rows.shape[1]}")
    return rows.reshape(-1, 5)


def _read_per_bin(path: Path) -> dict[str, float] | None:
    """A devkit ``plot_error`` file (``bin value`` per line) keyed like ``per_length``/``per_speed``; None if absent."""
    if not path.is_file():
        return None
    rows = np.loadtxt(path, ndmin=2)
    return {f"{row[0]:g}": float(row[1]) for row in rows.reshape(-1, 2)}


def _rel(ours: float, theirs: float) -> float:
    if math.isnan(ours) and math.isnan(theirs):
        return 0.0
    return abs(ours - theirs) / max(abs(theirs), 1e-300)


def _same4(a: float, b: float) -> bool:
    return f"{a:.4g}" == f"{b:.4g}"


def compare(gt_dir: Path, results: Path, seqs: list[str], *, rtol: float) -> dict:
    """Our figures (float64, and with ``devkit_float32``) beside the devkit's, per sequence and overall.

    A row is ``{"seq", "kind", "figure", "devkit", "f64", "f32", "rel64", "rel32"}``; ``kind`` is
    "sequence", "segment", "length", "speed", "overall", "length (avg)" or "speed (avg)". For the "max segment" rows the f64/f32
    entries are already the largest relative difference over the segments; for the "bins" rows
    the counts of bins with ≥ 3 segments, and the relative difference is 1 where the sets differ.
    """
    rows: list[dict] = []
    parts: dict[bool, list] = {False: [], True: []}

    def add(label: str, what: str, theirs: float, ours: dict[bool, float], *, kind: str,
            is_rel: bool = False, rel: dict[bool, float] | None = None) -> None:
        exact = is_rel or rel is not None
        rel = rel or {k: (v if is_rel else _rel(v, theirs)) for k, v in ours.items()}
        rows.append({"seq": label, "kind": kind, "figure": what, "devkit": theirs, "f64": ours[False], "f32": ours[True],
                     "rel64": rel[False], "rel32": rel[True],
                     "same4_64": None if exact else _same4(ours[False], theirs),
                     "same4_32": None if exact else _same4(ours[True], theirs)})

    def add_bins(label: str, prefix: str, summary: dict[bool, dict]) -> None:
        """The devkit's per-length (``tl``/``rl``) and per-speed (``ts``/``rs``) files beside ours."""
        for group, kind, unit, names in (("per_length", "length", "m", ("tl", "rl")), ("per_speed", "speed", "m/s", ("ts", "rs"))):
            kind = kind + (" (avg)" if prefix == "avg" else "")
            for name, key, factor in zip(names, ("t_rel", "r_rel"), (_FRACTION_TO_PERCENT, _RAD_PER_M_TO_DEG_PER_100M)):
                theirs = _read_per_bin(results / "plot_error" / f"{prefix}_{name}.txt")
                if theirs is None:
                    continue
                ours = {m: {k for k, v in summary[m][group].items() if v["segments"] >= metrics.DEVKIT_MIN_SEGMENTS} for m in summary}
                add(label, f"{name} bins (>= 3 segments)", len(theirs), {m: len(ours[m]) for m in ours}, kind=kind,
                    rel={m: 0.0 if ours[m] == set(theirs) else 1.0 for m in ours})
                for b, value in theirs.items():
                    add(label, f"{key} @{b} {unit}", factor * value,
                        {m: summary[m][group].get(b, {key: math.nan})[key] for m in summary}, kind=kind)

    for seq in seqs:
        gt, est = metrics.read_pose_pair(gt_dir / f"{seq}.txt", results / "data" / f"{seq}.txt")
        dev = _read_segments(results / "errors" / f"{seq}.txt")
        seg, summary = {}, {}
        for mode in (False, True):
            seg[mode] = metrics.segment_errors(gt, est, devkit_float32=mode)
            summary[mode] = metrics.drift_summary(seg[mode])
            parts[mode].append(seg[mode])
            s = seg[mode]
            if len(s) != dev.shape[0] or not (np.array_equal(dev[:, 0].astype(int), s.first_frame) and np.allclose(dev[:, 3], s.length)):
                raise SystemExit(f"sequence {seq}: the devkit has {dev.shape[0]} segments, we have {len(s)} "
                                 f"(devkit_float32={mode}), or their (start, length) differ")
        add(seq, "segments", dev.shape[0], {m: summary[m]["segments"] for m in seg}, kind="sequence")
        # Devkit per-sequence mean: float64 mean of its per-segment errors (its stats.txt is per run).
        add(seq, "t_rel %", _FRACTION_TO_PERCENT * dev[:, 2].mean(), {m: summary[m]["t_rel"] for m in seg}, kind="sequence")
        add(seq, "r_rel deg/100m", _RAD_PER_M_TO_DEG_PER_100M * dev[:, 1].mean(), {m: summary[m]["r_rel"] for m in seg}, kind="sequence")
        for col, name, key in ((2, "t_err", "t_err"), (1, "r_err", "r_err"), (4, "speed", "speed")):
            worst = {m: float(np.max(np.abs(getattr(seg[m], key) - dev[:, col]) / np.maximum(dev[:, col], 1e-300), initial=0.0)) for m in seg}
            add(seq, f"max segment {name} rel", 0.0, worst, is_rel=True, kind="segment")
        add_bins(seq, seq, summary)
    total = {m: metrics.drift_summary(parts[m]) for m in parts}
    t_err, r_err = np.loadtxt(results / "stats.txt")
    label = "+".join(seqs)
    add(label, "t_rel % (stats.txt)", _FRACTION_TO_PERCENT * t_err, {m: total[m]["t_rel"] for m in total}, kind="overall")
    add(label, "r_rel deg/100m (stats.txt)", _RAD_PER_M_TO_DEG_PER_100M * r_err, {m: total[m]["r_rel"] for m in total}, kind="overall")
    add_bins(label, "avg", total)
    by_kind = {}
    for r in rows:
        if r["figure"].endswith("(>= 3 segments)") or r["figure"].startswith("max segment"):
            continue  # bin sets and segment maxima are reported apart from the figures
        k = by_kind.setdefault(r["kind"], {"figures": 0, "max_rel64": 0.0, "max_rel32": 0.0})
        k["figures"] += 1
        k["max_rel64"], k["max_rel32"] = max(k["max_rel64"], r["rel64"]), max(k["max_rel32"], r["rel32"])
    return {"rows": rows, "rtol": rtol, "ok": all(r["rel32"] <= rtol for r in rows), "by_kind": by_kind,
            "max_rel64": max(r["rel64"] for r in rows), "max_rel32": max(r["rel32"] for r in rows),
            "all_same4_64": all(r["same4_64"] is not False for r in rows),
            "all_same4_32": all(r["same4_32"] is not False for r in rows)}


def _mark(same: bool | None) -> str:
    return "-" if same is None else ("same" if same else "DIFF")


def _print_table(report: dict) -> None:
    print(f"{'seq':<8} {'figure':<28} {'devkit':>13} {'ours f64':>13} {'rel diff':>9} {'4 dig':>5} {'ours f32':>13} {'rel diff':>9} {'4 dig':>5}")
    for r in report["rows"]:
        print(f"{r['seq']:<8} {r['figure']:<28} {r['devkit']:>13.7g} {r['f64']:>13.7g} {r['rel64']:>9.1e} {_mark(r['same4_64']):>5}"
              f" {r['f32']:>13.7g} {r['rel32']:>9.1e} {_mark(r['same4_32']):>5}")
    print(f"largest relative difference: float64 {report['max_rel64']:.1e}, devkit_float32 {report['max_rel32']:.1e}; "
          f"all to 4 digits: float64 {report['all_same4_64']}, devkit_float32 {report['all_same4_32']}; "
          f"devkit_float32 within rtol {report['rtol']:g}: {report['ok']}")
    for kind, k in report["by_kind"].items():
        print(f"  {kind:<14} {k['figures']:>4} figures: largest relative difference float64 {k['max_rel64']:.1e}, devkit_float32 {k['max_rel32']:.1e}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("perturb", help="write perturbed estimates OUT/data/NN.txt")
    p.add_argument("--gt-poses", type=Path, required=True, help="folder of ground-truth NN.txt (12 or 13 columns)")
    p.add_argument("--seqs", nargs="+", required=True)
    p.add_argument("--out", type=Path, required=True, help="devkit result folder; estimates go to OUT/data/")
    p.add_argument("--scale", type=float, default=1.0, help="factor on every relative translation (default 1)")
    p.add_argument("--heading-bias-deg", type=float, default=0.0, help="extra heading change per frame, degrees")
    p.add_argument("--rot-sigma-deg", type=float, default=0.0, help="rotation noise per frame and axis, degrees")
    p.add_argument("--trans-sigma-m", type=float, default=0.0, help="translation noise per frame and axis, metres")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--twelve-columns-to", type=Path, help="also write the GT here as 12-column files (the devkit reads only those)")
    s = sub.add_parser("synth", help="write a long synthetic ground-truth path GT/NN.txt")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--seq", required=True)
    s.add_argument("--frames", type=int, default=3000)
    s.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("compare", help="our figures beside the devkit's")
    c.add_argument("--gt-poses", type=Path, required=True)
    c.add_argument("--results", type=Path, required=True, help="the devkit's result folder (data/, errors/, plot_error/, stats.txt)")
    c.add_argument("--seqs", nargs="+", required=True, help="the sequences of that devkit run, in its order")
    c.add_argument("--rtol", type=float, default=1e-5, help="largest relative difference accepted for devkit_float32 figures (default 1e-5)")
    c.add_argument("--json", type=Path, help="also write the table here")
    args = parser.parse_args(argv)

    if args.cmd == "perturb":
        for seq in args.seqs:
            gt = kitti.read_poses(args.gt_poses / f"{seq}.txt")
            est = perturb(gt, scale=args.scale, heading_bias_deg=args.heading_bias_deg, rot_sigma_deg=args.rot_sigma_deg,
                          trans_sigma_m=args.trans_sigma_m, seed=args.seed)
            kitti.write_poses(args.out / "data" / f"{seq}.txt", est)
            if args.twelve_columns_to:
                kitti.write_poses(args.twelve_columns_to / f"{seq}.txt", gt)
        return 0
    if args.cmd == "synth":
        kitti.write_poses(args.out / f"{args.seq}.txt", synth_path(args.frames, seed=args.seed))
        return 0
    report = compare(args.gt_poses, args.results, args.seqs, rtol=args.rtol)
    _print_table(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
