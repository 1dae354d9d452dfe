"""Tests for vocal_jax.report and the drift figures of vocal_jax.plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vocal_jax import metrics, plots, report


def straight(n: int, spacing: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = spacing * np.arange(n)
    return poses


def speed_results() -> dict:
    """Two sequences: 12.5 m/s (segments at 12.2–12.5 m/s: bins 12 and 14) and a short one at
    10.2 m/s whose single segment is at exactly 10 m/s (bin 10 only, 1 segment)."""
    segs, kitti = [], {}
    for name, n, spacing in (("01", 1001, 1.25), ("02", 105, 1.02)):
        gt = straight(n, spacing)
        est = gt.copy()
        est[:, :3, 3] *= 1.05
        segs.append(metrics.segment_errors(gt, est))
        kitti[name] = metrics.drift_summary(segs[-1])
    kitti["all"] = metrics.drift_summary(segs)
    ate = {s: {"se3": 0.0, "sim3": 0.0} for s in ("01", "02")}
    return {"kitti": kitti, "ate": ate}


def test_report_has_the_speed_table(tmp_path: Path) -> None:
    results = speed_results()
    per = results["kitti"]["all"]["per_speed"]
    assert {k: v["segments"] for k, v in per.items() if v["segments"]} == {"10": 1, "12": per["12"]["segments"], "14": per["14"]["segments"]}
    text = report.write(tmp_path, results, notes=[], method="estimate").read_text()
    assert "## Drift against speed (all sequences)" in text and "drift_vs_speed.png" not in text  # no figure yet
    plots.drift_vs_speed({"estimate": results["kitti"]["all"]}, tmp_path / "figures" / "drift_vs_speed.png")
    text = report.write(tmp_path, results, notes=[], method="estimate").read_text()
    assert "drift_vs_speed.png" in text
    table = [line for line in text.splitlines() if line.startswith("| ") and line[2].isdigit() and "." in line.split("|")[1]]
    assert [line.split("|")[1:3] for line in table] == [[" 36.0 ", " 10 "], [" 43.2 ", " 12 "], [" 50.4 ", " 14 "]]
    assert table[0].rstrip().endswith("| 1 † |")  # fewer than 3 segments: the devkit drops this bin
    cells = [c.strip() for c in table[1].split("|")[1:-1]]
    assert cells[2:] == [f"{per['12']['t_rel']:.2f}", f"{per['12']['r_rel']:.2f}", str(per["12"]["segments"])]


def test_report_without_per_speed_has_no_speed_table(tmp_path: Path) -> None:
    results = speed_results()
    for summary in results["kitti"].values():
        del summary["per_speed"]  # metrics written before per_speed existed
    text = report.write(tmp_path, results, notes=[], method="estimate").read_text()
    assert "Drift against speed" not in text and "drift_vs_speed" not in text
    assert "## Visual odometry" in text


def test_drift_vs_speed_leaves_out_bins_below_three_segments(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    captured = {}
    save = plots._save

    def keep(fig, out):
        captured["lines"] = [[(line.get_xdata().tolist(), line.get_ydata().tolist()) for line in ax.get_lines()] for ax in fig.axes]
        return save(fig, out)

    monkeypatch.setattr(plots, "_save", keep)
    summary = speed_results()["kitti"]["all"]
    out = plots.drift_vs_speed({"estimate": summary}, tmp_path / "figures" / "drift_vs_speed.png")
    assert out.is_file() and out.stat().st_size > 0
    (t_x, t_y), (r_x, r_y) = captured["lines"][0][0], captured["lines"][1][0]
    assert t_x == r_x == pytest.approx([43.2, 50.4])  # km/h; bin 10 (1 segment) left out
    assert t_y == [summary["per_speed"][k]["t_rel"] for k in ("12", "14")]
    assert r_y == [summary["per_speed"][k]["r_rel"] for k in ("12", "14")]
