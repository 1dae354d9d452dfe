"""``metrics.json`` and ``report.md``: the paper's tables from an evaluation's figures.

Table 2 layout (t_rel / r_rel per sequence, one row per method), drift against speed (the
devkit's speed bins, over all sequences) and Table 1 layout (Spearman r_s and Kendall r_k per DoF
per sequence), followed by ATE and notes saying exactly what was computed. Non-finite figures are
written as ``null`` in JSON and ``–`` in the tables.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from vocal_jax import DOF_NAMES, atomic
from vocal_jax.metrics import DEVKIT_MIN_SEGMENTS, DEVKIT_SPEED_HALF_WIDTH
from vocal_jax.pair_errors import MIN_FORWARD_M

METHOD_NAMES = {
    "vocal": "VOCAL (this run)",
    "classical": "Classical VO (essential matrix, GT scale)",
    "constant_mean": "Constant mean motion",
    "estimate": "Estimate",
}
DRIFT_NOTE = (
    "KITTI drift as the official devkit computes it: start frames every 10th frame; segment "
    "lengths 100–800 m along the ground-truth path, each ending at the first frame whose "
    "distance exceeds start + length; t_rel = mean ‖t(E)‖ / length in %, r_rel = mean rotation "
    "angle of E / length in deg/100 m, E = inv(ΔT_est)·ΔT_gt, the mean flat over all segments; "
    "no scale or pose alignment."
)
SPEED_NOTE = (
    "Drift against speed as the devkit's saveErrorPlots bins it: a segment's speed is its nominal "
    "length over last − first + 1 frames of 0.1 s; bin c (2, 4, …, 24 m/s) averages the "
    f"segments with |speed − c| < {DEVKIT_SPEED_HALF_WIDTH:g} m/s, so neighbouring bins overlap; "
    "km/h = m/s × 3.6, as the devkit's plots."
)
ATE_NOTE = "ATE: RMSE of positions after the best rigid SE(3) alignment (Umeyama, evo); the Sim(3) line also fits a scale."
CLASSICAL_NOTE = (
    "The classical baseline is monocular (corners, essential matrix, recoverPose): it cannot see "
    "metric scale, so each pair's translation length is taken from the ground truth."
)

PAIR_NOTE = (
    "Per-pair errors (defined on any clip, also one shorter than the devkit's 100 m): forward "
    "speed = z of each pair's relative motion; its error |z_est − z_true| / |z_true| (median over "
    f"pairs whose true z ≥ {MIN_FORWARD_M:g} m) and the median of z_est / z_true; path ratio = Σ‖t_est‖ / "
    "Σ‖t_true‖; rotation = angle of inv(R_true)·R_est; heading = |pitch_est − pitch_true| (the turn "
    "about the camera's vertical axis); medians over pairs, degrees."
)


def jsonable(x: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays converted, NaN and inf as None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def fmt(v: Any, digits: int = 2) -> str:
    """A figure as a table cell: ``digits`` decimals, ``–`` for None and non-finite values."""
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def drift_table(rows: dict[str, dict[str, dict]], sequences: list[str]) -> str:
    """Markdown: one row per method, one ``t_rel / r_rel`` column per sequence and overall."""
    head = "| Method | " + " | ".join(sequences) + " | all |\n|---|" + "---|" * (len(sequences) + 1) + "\n"
    body = ""
    for method, kitti in rows.items():
        cells = [f"{fmt(kitti[s]['t_rel'])} / {fmt(kitti[s]['r_rel'])}" if s in kitti else "–" for s in [*sequences, "all"]]
        body += f"| {METHOD_NAMES.get(method, method)} | " + " | ".join(cells) + " |\n"
    return head + body


def speed_table(rows: dict[str, dict[str, dict]]) -> str:
    """Markdown: one row per speed bin, ``t_rel``, ``r_rel`` and segments per method.

    Args:
      rows: method → its ``per_speed`` figures (:func:`vocal_jax.metrics.drift_summary`).

    Bins without a segment in any method are left out; a segment count below the devkit's
    minimum of 3 is marked †, as the devkit writes no figure for such a bin.
    """
    centres = sorted({c for per in rows.values() for c in per}, key=float)
    centres = [c for c in centres if any(per.get(c, {}).get("segments", 0) for per in rows.values())]
    names = [METHOD_NAMES.get(m, m) for m in rows]
    head = "| speed (km/h) | (m/s) | " + " | ".join(f"{n} t_rel % | {n} r_rel deg/100 m | {n} segments" for n in names) + " |\n"
    head += "|---|---|" + "---|---|---|" * len(rows) + "\n"
    body = ""
    for c in centres:
        cells = []
        for per in rows.values():
            fig = per.get(c, {"t_rel": None, "r_rel": None, "segments": 0})
            n = fig["segments"]
            cells += [fmt(fig["t_rel"]), fmt(fig["r_rel"]), f"{n}{' †' if 0 < n < DEVKIT_MIN_SEGMENTS else ''}"]
        body += f"| {3.6 * float(c):.1f} | {float(c):g} | " + " | ".join(cells) + " |\n"
    return head + body


def pair_table(rows: dict[str, dict[str, dict]], sequences: list[str]) -> str:
    """Markdown: one row per sequence (and all) and method, the :func:`vocal_jax.pair_errors.pair_summary` figures."""
    head = ("| Sequence | Method | pairs | forward-speed error % | speed ratio | path ratio | rotation deg | heading deg |\n"
            "|---|---|---|---|---|---|---|---|\n")
    body = ""
    for s in [*sequences, "all"]:
        for method, pairs in rows.items():
            if s not in pairs:
                continue
            p = pairs[s]
            body += (f"| {s} | {METHOD_NAMES.get(method, method)} | {p['pairs']} | {fmt(p['forward_error_pct'], 1)} | "
                     f"{fmt(p['speed_ratio'], 3)} | {fmt(p['path_ratio'], 3)} | {fmt(p['rotation_deg'], 3)} | {fmt(p['heading_deg'], 3)} |\n")
    return head + body


def turn_table(rows: dict[str, dict[str, dict]]) -> str:
    """Markdown: per method, the :func:`vocal_jax.pair_errors.by_turn` bins of all sequences' pairs."""
    head = ("| Turn rate (true heading change a pair) | Method | pairs | forward-speed error % | speed ratio | rotation deg | heading deg |\n"
            "|---|---|---|---|---|---|---|\n")
    body = ""
    for turn in dict.fromkeys(t for bins in rows.values() for t in bins):
        for method, bins in rows.items():
            if turn in bins:
                p = bins[turn]
                body += (f"| {turn} | {METHOD_NAMES.get(method, method)} | {p['pairs']} | {fmt(p['forward_error_pct'], 1)} | "
                         f"{fmt(p['speed_ratio'], 3)} | {fmt(p['rotation_deg'], 3)} | {fmt(p['heading_deg'], 3)} |\n")
    return head + body


def ranking_tables(ranking: dict[str, dict[str, dict]]) -> str:
    """Markdown: paper Table 1, two halves (x, y, z; roll, pitch, yaw), r_s and r_k per DoF."""
    out = ""
    for dofs in (DOF_NAMES[:3], DOF_NAMES[3:]):
        out += "| Sequence | " + " | ".join(f"{d} r_s | {d} r_k" for d in dofs) + " |\n|---|" + "---|---|" * len(dofs) + "\n"
        for name, per in ranking.items():
            out += f"| {name} | " + " | ".join(f"{fmt(per[d]['spearman'], 3)} | {fmt(per[d]['kendall'], 3)}" for d in dofs) + " |\n"
        out += "\n"
    return out


def world_table(by_world: dict[str, Any], method: str = "vocal") -> str:
    """Markdown: drift on world families seen in training against families never seen."""
    fams = by_world["families"]
    text = "## Drift by world family (t_rel % / r_rel deg/100 m)\n\n"
    text += f"Trained on {', '.join(by_world['train_families'])}. " + ", ".join(f"{s}: {f}" for s, f in fams.items()) + ".\n\n"
    groups = [g for g in ("in_family", "out_of_family") if g in by_world]
    text += "| Method | " + " | ".join(f"{g.replace('_', '-')} ({', '.join(by_world[g]['sequences'])})" for g in groups) + " |\n|---|" + "---|" * len(groups) + "\n"
    for m in by_world[groups[0]]:
        if m == "sequences":
            continue
        text += f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(f"{fmt(by_world[g][m]['t_rel'])} / {fmt(by_world[g][m]['r_rel'])}" for g in groups) + " |\n"
    if len(groups) == 2 and by_world["in_family"][method]["t_rel"] and by_world["out_of_family"][method]["t_rel"] is not None:
        ratio = by_world["out_of_family"][method]["t_rel"] / by_world["in_family"][method]["t_rel"]
        text += f"\nOut-of-family t_rel is {ratio:.2f}× the in-family t_rel.\n"
    return text + "\n"


def _by_method(results: dict[str, Any], key: str, method: str) -> dict[str, Any]:
    """``results[key]`` under ``method``, then each baseline's ``key`` entry under its own name."""
    return {method: results[key], **{m: r[key] for m, r in results.get("baselines", {}).items() if key in r}}


def write(out: str | Path, results: dict[str, Any], *, notes: list[str], method: str = "vocal") -> Path:
    """Write ``OUT/metrics.json`` and ``OUT/report.md``; returns the report's path."""
    out = Path(out)
    atomic.write_text(out / "metrics.json", json.dumps(jsonable(results), indent=2, allow_nan=False))
    sequences = [s for s in results["kitti"] if s != "all"]
    rows = _by_method(results, "kitti", method)
    text = "# Evaluation\n\n" + "".join(f"- {n}\n" for n in notes) + "\n"
    text += "## Visual odometry (t_rel % / r_rel deg/100 m), paper Table 2 layout\n\n" + drift_table(rows, sequences)
    text += "\nSegments per sequence: " + ", ".join(f"{s}: {results['kitti'][s]['segments']}" for s in sequences) + "\n\n"
    text += "## Drift against speed (all sequences)\n\n"
    text += (f"Bins of ±{DEVKIT_SPEED_HALF_WIDTH:g} m/s around each centre (they overlap: a segment counts in one or two); "
             f"† fewer than {DEVKIT_MIN_SEGMENTS} segments, a bin the devkit does not write; bins without segments are left out.\n\n")
    text += speed_table({m: k["all"]["per_speed"] for m, k in rows.items()}) + "\n"
    if "drift_sources" in results and results["kitti"]["all"]["segments"]:
        text += ("## Where the drift is made (t_rel % / r_rel deg/100 m)\n\n"
                 "The same trajectories chained again with some of each pair's six numbers taken from the ground truth: "
                 "the heading (pitch), the forward motion (z), or both.\n\n"
                 + drift_table({"as predicted": results["kitti"], **results["drift_sources"]}, sequences) + "\n")
    if "pairs" in results:
        text += "## Per-pair errors (any clip length)\n\n" + pair_table(_by_method(results, "pairs", method), sequences) + "\n"
    if "pairs_by_turn" in results:
        text += ("## Per-pair errors by turn rate (all sequences)\n\n"
                 "Compare clips at the same turn rate: a model's heading error grows with how fast the car turns.\n\n"
                 + turn_table(_by_method(results, "pairs_by_turn", method)) + "\n")
    if "by_world" in results:
        text += world_table(results["by_world"], method)
    text += "## Absolute trajectory error (m)\n\n| Sequence | ATE after SE(3) alignment |\n|---|---|\n"
    for s in sequences:
        text += f"| {s} | {fmt(results['ate'][s]['se3'], 3)} |\n"
    text += "\nSim(3) (scale also fitted), on its own line, not the default: " + ", ".join(f"{s}: {fmt(results['ate'][s]['sim3'], 3)}" for s in sequences) + "\n\n"
    if "ranking" in results:
        text += "## Feature ranking (Spearman r_s, Kendall r_k), paper Table 1 layout\n\n"
        text += "Between each DoF and the first principal component of its head's features, fitted on training pairs (sign: positive training correlation).\n\n"
        text += ranking_tables(results["ranking"])
    text += "## What was computed\n\n" + f"- {DRIFT_NOTE}\n" + f"- {SPEED_NOTE}\n" + (f"- {PAIR_NOTE}\n" if "pairs" in results else "") + f"- {ATE_NOTE}\n"
    if "classical" in results.get("baselines", {}):
        text += f"- {CLASSICAL_NOTE}\n"
    speed_png = ", drift_vs_speed.png" if (out / "figures" / "drift_vs_speed.png").is_file() else ""
    text += f"\nFigures: `figures/` (trajectory_NN.png, latent_NN.png, predictions_NN.png, drift_vs_length.png{speed_png}).\n"
    atomic.write_text(out / "report.md", text)
    return out / "report.md"

