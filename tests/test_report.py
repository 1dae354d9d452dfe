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


# --- jsonable, the Table 1 / Table 2 layouts, metrics.json and report.md ------------------------


def test_jsonable_plain_values_and_non_finite_as_null() -> None:
    import json

    x = {
        1: np.float32(0.5), "i": np.int64(3), "a": np.array([[1.0, np.nan], [np.inf, -2.0]]),
        "t": (np.float64(-np.inf), 2), "s": "text", "n": None, "b": True, "f": float("nan"),
    }
    out = report.jsonable(x)
    assert out == {"1": 0.5, "i": 3, "a": [[1.0, None], [None, -2.0]], "t": [None, 2], "s": "text", "n": None, "b": True, "f": None}
    assert type(out["i"]) is int and type(out["1"]) is float
    assert json.loads(json.dumps(out, allow_nan=False)) == out


def _figure(t: float, r: float, segments: int = 5) -> dict:
    return {"t_rel": t, "r_rel": r, "segments": segments}


def hand_results() -> dict:
    """Two sequences, VOCAL and one baseline; a NaN Kendall and a NaN drift figure."""
    ranking = {name: {d: {"spearman": 0.1 * (k + 1), "kendall": 0.05 * (k + 1)} for k, d in enumerate(("x", "y", "z", "roll", "pitch", "yaw"))} for name in ("03", "07")}
    ranking["07"]["yaw"]["kendall"] = float("nan")
    speeds = {"12": _figure(1.5, 0.6, 15)}  # the overall figures' speed bins, as drift_summary writes them
    return {
        "kitti": {"03": _figure(1.234, 0.5678, 12), "07": _figure(2.0, float("nan"), 3), "all": {**_figure(1.5, 0.6, 15), "per_speed": speeds}},
        "ate": {"03": {"se3": 1.23456, "sim3": 0.5}, "07": {"se3": float("nan"), "sim3": float("nan")}},
        "ranking": ranking,
        "baselines": {"constant_mean": {"kitti": {"03": _figure(50.0, 40.0), "all": {**_figure(50.0, 40.0), "per_speed": {"12": _figure(50.0, 40.0)}}}}},
    }


def test_drift_table_rows_and_cells() -> None:
    rows = {"vocal": hand_results()["kitti"], "constant_mean": hand_results()["baselines"]["constant_mean"]["kitti"]}
    lines = report.drift_table(rows, ["03", "07"]).splitlines()
    assert lines[0] == "| Method | 03 | 07 | all |" and lines[1] == "|---|---|---|---|"
    assert lines[2] == "| VOCAL (this run) | 1.23 / 0.57 | 2.00 / – | 1.50 / 0.60 |"
    assert lines[3] == "| Constant mean motion | 50.00 / 40.00 | – | 50.00 / 40.00 |"  # no figure for 07: –
    assert len(lines) == 4


def test_ranking_tables_two_halves() -> None:
    text = report.ranking_tables(hand_results()["ranking"])
    lines = [line for line in text.splitlines() if line]
    assert lines[0] == "| Sequence | x r_s | x r_k | y r_s | y r_k | z r_s | z r_k |"
    assert lines[2] == "| 03 | 0.100 | 0.050 | 0.200 | 0.100 | 0.300 | 0.150 |"
    assert lines[4] == "| Sequence | roll r_s | roll r_k | pitch r_s | pitch r_k | yaw r_s | yaw r_k |"
    assert lines[7] == "| 07 | 0.400 | 0.200 | 0.500 | 0.250 | 0.600 | – |"
    assert len(lines) == 8


def test_write_metrics_json_and_report_md(tmp_path: Path) -> None:
    import json

    results = hand_results()
    path = report.write(tmp_path / "eval", results, notes=["Checkpoint: step 6 of RUN."])
    assert path == tmp_path / "eval" / "report.md"
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())  # strict JSON: NaN became null
    assert saved["kitti"]["07"]["r_rel"] is None and saved["ate"]["07"]["se3"] is None
    assert saved["kitti"]["03"] == {"t_rel": 1.234, "r_rel": 0.5678, "segments": 12}
    assert saved["ranking"]["07"]["yaw"] == {"spearman": pytest.approx(0.6), "kendall": None}
    text = path.read_text()
    assert text.startswith("# Evaluation\n\n- Checkpoint: step 6 of RUN.\n")
    for row in (
        "| VOCAL (this run) | 1.23 / 0.57 | 2.00 / – | 1.50 / 0.60 |",
        "| Constant mean motion | 50.00 / 40.00 | – | 50.00 / 40.00 |",
        "| 03 | 1.235 |",  # ATE (SE(3)), 3 digits
        "| 07 | – |",
        "| 03 | 0.100 | 0.050 | 0.200 | 0.100 | 0.300 | 0.150 |",
        "Segments per sequence: 03: 12, 07: 3",
        "Sim(3) (scale also fitted), on its own line, not the default: 03: 0.500, 07: –",
    ):
        assert row in text, row
    assert not any(p.name.startswith(".") for p in (tmp_path / "eval").iterdir()), "no temporary file left"


def test_world_table_states_the_gap_between_seen_and_unseen_families() -> None:
    fig = lambda t, r: {"t_rel": t, "r_rel": r, "segments": 3}  # noqa: E731
    by_world = {
        "families": {"05": "street", "07": "parking"}, "train_families": ["street", "suburb"],
        "in_family": {"vocal": fig(4.0, 2.0), "classical": fig(1.0, 0.5), "sequences": ["05"]},
        "out_of_family": {"vocal": fig(6.0, 3.0), "classical": fig(1.2, 0.6), "sequences": ["07"]},
    }
    text = report.world_table(by_world)
    assert "Trained on street, suburb. 05: street, 07: parking." in text
    assert "| in-family (05) | out-of-family (07) |" in text
    assert "| VOCAL (this run) | 4.00 / 2.00 | 6.00 / 3.00 |" in text
    assert "| Classical VO (essential matrix, GT scale) | 1.00 / 0.50 | 1.20 / 0.60 |" in text
    assert "Out-of-family t_rel is 1.50× the in-family t_rel." in text
