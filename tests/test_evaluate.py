"""`vocal-jax eval` on a real (tiny) trained run (the session's, tests/conftest.py), the
results-folder mode, and one end-to-end sweep."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import TrainedRun, one_line_error
from vocal_jax import DOF_NAMES, baselines, cli, geometry, metrics, pair_errors
from vocal_jax.data import kitti
from vocal_jax.evaluate import evaluate_run, score_results


def _png_ok(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_run_writes_everything(trained_run: TrainedRun, tmp_path: Path) -> None:
    """Every output of `eval` on a run: the chained poses, the scores of VOCAL and of both
    baselines (checked against the metrics recomputed here), the report, the figures, and
    drift grouped by world family."""
    root = trained_run.root
    out = tmp_path / "eval"
    res = evaluate_run(trained_run.run, out=out, progress=False)
    gt = kitti.open_sequence(root, "02").poses
    est = kitti.read_poses(out / "poses" / "02.txt")
    assert est.shape == gt.shape
    np.testing.assert_allclose(est[0], np.eye(4), atol=1e-12)
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["checkpoint"]["step"] == 12  # no validation: the best is the latest
    assert set(saved["kitti"]) == {"02", "all"} and saved["kitti"]["02"]["segments"] == metrics.kitti_drift(gt, est)["segments"] > 0
    assert saved["kitti"]["02"]["t_rel"] == pytest.approx(metrics.kitti_drift(gt, est)["t_rel"], rel=1e-6)
    assert set(saved["ranking"]["02"]) == set(DOF_NAMES) and set(saved["ranking"]["02"]["z"]) == {"spearman", "kendall"}
    assert set(saved["ate"]["02"]) >= {"se3", "sim3"}
    assert set(saved["baselines"]) == {"classical", "constant_mean"}
    assert saved["baselines"]["classical"]["info"]["02"]["pairs"] == len(gt) - 1
    # The constant-mean row chains the training mean: its poses are the hand-built products
    # mean, mean·mean, …, and its drift is theirs.
    mean = np.mean(np.concatenate([geometry.relative_6dof(kitti.open_sequence(root, n).poses) for n in ("00", "01")]), axis=0)
    step = geometry.se3_from_6dof(mean)
    manual = [np.eye(4)]
    for _ in range(len(gt) - 1):
        manual.append(manual[-1] @ step)
    const = metrics.kitti_drift(gt, np.stack(manual))
    assert saved["baselines"]["constant_mean"]["kitti"]["02"]["t_rel"] == pytest.approx(const["t_rel"], rel=1e-6)
    # Per-pair errors (docs/conventions.md §12) of every method, recomputed from the written poses.
    by_hand = pair_errors.pair_summary(pair_errors.pair_errors(gt, est))
    assert saved["pairs"]["02"]["pairs"] == len(gt) - 1 and saved["pairs"]["02"] == pytest.approx(saved["pairs"]["all"])
    for key in ("forward_error_pct", "speed_ratio", "path_ratio", "rotation_deg", "heading_deg"):
        assert saved["pairs"]["02"][key] == pytest.approx(by_hand[key], rel=1e-6), key
    assert saved["baselines"]["constant_mean"]["pairs"]["02"]["speed_ratio"] == pytest.approx(
        pair_errors.pair_summary(pair_errors.pair_errors(gt, np.stack(manual)))["speed_ratio"], rel=1e-9
    )
    assert saved["baselines"]["classical"]["pairs"]["02"]["path_ratio"] == pytest.approx(1.0, abs=1e-6)  # its scale is the ground truth's
    # The same pairs by turn rate: the bins hold every pair once, each bin recomputed by hand.
    turns = pair_errors.by_turn(pair_errors.pair_errors(gt, est))
    assert list(saved["pairs_by_turn"]) == list(turns) and sum(b["pairs"] for b in turns.values()) == len(gt) - 1
    for turn, by_hand_bin in turns.items():
        assert saved["pairs_by_turn"][turn] == pytest.approx(by_hand_bin, rel=1e-6), turn
    assert set(saved["baselines"]["classical"]["pairs_by_turn"]) == set(pair_errors.by_turn(pair_errors.pair_errors(gt, gt)))
    # Where the drift is made: the written trajectory chained again with the true heading, the
    # true forward motion or both, recomputed here.
    assert list(saved["drift_sources"]) == list(metrics.DRIFT_SOURCES)
    for variant, dofs in metrics.DRIFT_SOURCES.items():
        by_hand_drift = metrics.kitti_drift(gt, metrics.with_truth(gt, est, dofs))
        assert saved["drift_sources"][variant]["02"]["t_rel"] == pytest.approx(by_hand_drift["t_rel"], rel=1e-6), variant
        assert saved["drift_sources"][variant]["all"]["segments"] == by_hand_drift["segments"]
    # The classical row (computed on an eval's workers, kept in the cache by the shared run's
    # first eval) is classical_vo on the sequence's frames.
    seq = kitti.open_sequence(root, "02")
    direct, _ = baselines.classical_vo([kitti.read_image(p) for p in seq.images], seq.intrinsics, seq.poses)
    assert saved["baselines"]["classical"]["kitti"]["02"]["t_rel"] == pytest.approx(metrics.kitti_drift(gt, direct)["t_rel"], rel=1e-9)
    text = (out / "report.md").read_text()
    for needle in ("| VOCAL (this run) |", "| Classical VO (essential matrix, GT scale) |", "| Constant mean motion |", "x r_s", "pitch r_k", "Sim(3)", "ground truth", "## Per-pair errors", "| 02 | VOCAL (this run) | 119 |",
                   "## Where the drift is made", "| true heading and forward |"):
        assert needle in text
    first_bin, counts = next(iter(turns.items()))
    assert "## Per-pair errors by turn rate" in text and f"| {first_bin} | VOCAL (this run) | {counts['pairs']} |" in text
    for name in ("trajectory_02", "latent_02", "predictions_02", "drift_vs_length", "drift_vs_speed"):
        assert _png_ok(out / "figures" / f"{name}.png"), name
    assert res["kitti"]["all"]["segments"] == saved["kitti"]["all"]["segments"]
    # Drift grouped by world family: 02 is out of family, and its group's drift is its own.
    by_world = saved["by_world"]
    assert by_world["families"] == {"02": "parking"} and by_world["train_families"] == ["street"]
    assert "in_family" not in by_world and by_world["out_of_family"]["sequences"] == ["02"]
    assert by_world["out_of_family"]["vocal"]["t_rel"] == pytest.approx(saved["kitti"]["02"]["t_rel"], rel=1e-9)
    assert by_world["out_of_family"]["classical"]["t_rel"] == pytest.approx(saved["baselines"]["classical"]["kitti"]["02"]["t_rel"], rel=1e-9)
    assert "## Drift by world family" in text and "Trained on street. 02: parking." in text


def test_a_second_eval_reads_the_classical_baseline_it_kept(trained_run: TrainedRun, tmp_path: Path) -> None:
    """The classical baseline depends only on the frames: the second eval of the same sequence
    reads it from the flow cache's folder (written once, by the first), and it is the baseline
    computed from the frames here. (What invalidates it: tests/test_baselines.py.)"""
    cache = tmp_path / "cache"
    shutil.copytree(trained_run.cache, cache)
    cached = cache / "02" / baselines.CLASSICAL_FILE
    cached.unlink()  # the shared run's own eval kept one
    first = evaluate_run(trained_run.run, cache_dir=cache, out=tmp_path / "first", progress=False)
    stamp = cached.stat().st_mtime_ns
    second = evaluate_run(trained_run.run, cache_dir=cache, out=tmp_path / "second", progress=False)
    assert cached.stat().st_mtime_ns == stamp  # read, not written again
    assert second["baselines"]["classical"]["kitti"] == first["baselines"]["classical"]["kitti"]
    seq = kitti.open_sequence(trained_run.root, "02")
    direct, _ = baselines.classical_vo([kitti.read_image(p) for p in seq.images], seq.intrinsics, seq.poses)
    assert second["baselines"]["classical"]["kitti"]["02"]["t_rel"] == pytest.approx(metrics.kitti_drift(seq.poses, direct)["t_rel"], rel=1e-9)


def test_eval_cli_with_a_chosen_step(trained_run: TrainedRun, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = trained_run.run
    assert cli.main(["eval", str(run), "--step", "8", "--no-classical", "--no-progress", "--out", str(tmp_path / "eval8")]) == 0
    assert "report:" in capsys.readouterr().out
    assert json.loads((tmp_path / "eval8" / "metrics.json").read_text())["checkpoint"]["step"] == 8
    assert cli.main(["eval", str(run), "--step", "3", "--no-progress", "--out", str(tmp_path / "eval3")]) == 2
    assert "no checkpoint of step 3" in capsys.readouterr().err


def test_a_clip_shorter_than_100_m_is_scored_pair_by_pair(tmp_path, capsys):
    """No drift segment exists on 30 m of path: the command says so and gives the per-pair figures."""
    rel = np.zeros((30, 6))
    rel[:, 2] = 1.0
    (tmp_path / "gt").mkdir()
    (tmp_path / "results").mkdir()
    kitti.write_poses(tmp_path / "gt" / "01.txt", geometry.chain(geometry.se3_from_6dof(rel)))
    kitti.write_poses(tmp_path / "results" / "01.txt", geometry.chain(geometry.se3_from_6dof(rel * [1, 1, 0.8, 1, 1, 1])))
    assert cli.main(["eval", "--results", str(tmp_path / "results"), "--gt-poses", str(tmp_path / "gt")]) == 0
    out = capsys.readouterr().out
    assert "no 100 m segment for KITTI drift; over 30 pairs: forward-speed error 20.0 % (median), path ratio 0.800" in out
    saved = json.loads((tmp_path / "results" / "eval" / "metrics.json").read_text())
    assert saved["kitti"]["01"]["segments"] == 0 and saved["pairs"]["01"]["speed_ratio"] == pytest.approx(0.8)
    assert "| 01 | Estimate | 30 | 20.0 | 0.800 | 0.800 |" in (tmp_path / "results" / "eval" / "report.md").read_text()


def test_score_a_results_folder(tmp_path, capsys):
    rng = np.random.default_rng(0)
    rel = np.zeros((300, 6))
    rel[:, 2] = 1.0
    rel[:, 4] = 0.01 * np.sin(np.arange(300) / 20)
    gt = geometry.chain(geometry.se3_from_6dof(rel))
    est = geometry.chain(geometry.se3_from_6dof(rel * [1, 1, 1.05, 1, 1, 1] + rng.normal(scale=1e-4, size=rel.shape)))
    (tmp_path / "gt").mkdir()
    kitti.write_poses(tmp_path / "gt" / "09.txt", gt)
    results = tmp_path / "results"
    results.mkdir()
    # The 13-column form, with a leading frame index.
    lines = [f"{i} " + " ".join(f"{v:.9e}" for v in p[:3].reshape(-1)) for i, p in enumerate(est)]
    (results / "09.txt").write_text("\n".join(lines) + "\n")
    assert cli.main(["eval", "--results", str(results), "--gt-poses", str(tmp_path / "gt")]) == 0
    saved = json.loads((results / "eval" / "metrics.json").read_text())
    expected = metrics.kitti_drift(kitti.read_poses(tmp_path / "gt" / "09.txt"), kitti.read_poses(results / "09.txt"))
    assert saved["kitti"]["09"]["t_rel"] == pytest.approx(expected["t_rel"], rel=1e-9)
    assert saved["kitti"]["09"]["t_rel"] == pytest.approx(5.0, abs=0.3)
    assert saved["pairs"]["09"]["speed_ratio"] == pytest.approx(1.05, abs=1e-3) and saved["pairs"]["all"]["pairs"] == 300
    # It turns at most 0.01 rad (0.57°) a pair: the two lower turn-rate bins, every pair once.
    assert list(saved["pairs_by_turn"]) == ["0–0.5°", "0.5–1.5°"] and sum(b["pairs"] for b in saved["pairs_by_turn"].values()) == 300
    assert "ranking" not in saved
    assert _png_ok(results / "eval" / "figures" / "trajectory_09.png")
    # A pose-count mismatch names both files.
    (results / "09.txt").write_text("\n".join(lines[:-5]) + "\n")
    assert cli.main(["eval", "--results", str(results), "--gt-poses", str(tmp_path / "gt")]) == 2
    err = capsys.readouterr().err
    assert "gt/09.txt" in err and "results/09.txt" in err


def test_score_results_needs_matching_files(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "g").mkdir()
    with pytest.raises(FileNotFoundError, match="no NN.txt with a matching ground-truth file"):
        score_results(tmp_path / "r", tmp_path / "g")


def test_a_missing_results_or_ground_truth_folder_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Fault: a missing --results/--gt-poses said "no NN.txt with a matching ground-truth file".
    Now it says which folder does not exist."""
    (tmp_path / "gt").mkdir()
    assert cli.main(["eval", "--results", str(tmp_path / "nowhere"), "--gt-poses", str(tmp_path / "gt")]) == 2
    one_line_error(capsys, "nowhere: --results folder not found")
    assert cli.main(["eval", "--results", str(tmp_path / "gt"), "--gt-poses", str(tmp_path / "none")]) == 2
    one_line_error(capsys, "none: --gt-poses folder not found")


@pytest.mark.slow
def test_a_variety_sweep_trains_evaluates_and_tabulates_its_runs(trained_run: TrainedRun, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The sweep end to end, on one point (the points themselves: tests/test_sweep.py): its
    overrides reach the run's config and win over the --set ones (train_fraction 0.5 given,
    1.0 trained), the run is evaluated, also on the clips of --clips (here the trained run's
    own drive 02, as another root would be), and the table, JSON and figure hold its row."""
    argv = ["sweep", "--config", "synthetic:runlocal", "--variety", "1", "--out", str(tmp_path / "sweep"), "--no-progress",
            "--clips", str(trained_run.root), "--clip-sequences", "02"]
    sets = [s.replace(str(trained_run.cache), str(tmp_path / "cache")) for s in trained_run.sets]
    for s in [*sets, "data.train_fraction=0.5"]:
        argv += ["--set", s]
    assert cli.main(argv) == 0
    data = json.loads((tmp_path / "sweep" / "variety_1" / "config.json").read_text())["data"]
    assert data["train_sequences"] == ["00"] and data["train_fraction"] == 1.0
    rows = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert [r["variety"] for r in rows] == [1] and set(rows[0]["spearman"]) == set(DOF_NAMES)
    assert "out_of_family_t_rel" in rows[0]  # 02 is a parking world
    text = (tmp_path / "sweep" / "sweep.md").read_text()
    assert text.startswith("# Variety study") and "| variety |" in text and "\n| 1 |" in text and "out-of-family t_rel %" in text
    clip = json.loads((tmp_path / "sweep" / "variety_1" / "eval-clips" / "metrics.json").read_text())["pairs"]["02"]
    assert rows[0]["clips"]["02"] == {k: clip[k] for k in ("forward_error_pct", "speed_ratio", "path_ratio", "heading_deg")}
    assert "| 02 forward-speed error % | 02 speed ratio |" in text
    assert _png_ok(tmp_path / "sweep" / "sweep.png")
    assert cli.main([*argv[:4], "3", *argv[5:]]) == 2  # more worlds than training sequences
    capsys.readouterr()
    swap = {str(trained_run.root): str(tmp_path / "nowhere"), str(tmp_path / "sweep"): str(tmp_path / "sweep2")}
    assert cli.main([swap.get(a, a) for a in argv]) == 2  # the clips are checked before any training
    assert "nowhere" in capsys.readouterr().err and not (tmp_path / "sweep2").exists()


def _ate_by_kabsch(gt: np.ndarray, est: np.ndarray) -> float:
    """ATE (SE(3)) by hand: the best rotation (scipy's Kabsch) of the centred positions."""
    from scipy.spatial.transform import Rotation

    y, x = gt[:, :3, 3], est[:, :3, 3]
    a, b = y - y.mean(axis=0), x - x.mean(axis=0)
    rot, _ = Rotation.align_vectors(a, b)
    return float(np.sqrt(np.mean(np.sum((a - rot.apply(b)) ** 2, axis=1))))


def test_a_model_that_predicts_the_labels_gives_back_the_ground_truth(trained_run: TrainedRun, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A stand-in predict program answers every flow with its pair's true label, standardised
    as the heads were trained ((label − mean) / std): evaluation must map it back to metres and
    radians, chain it, and write the chained labels (1e-9), i.e. the ground truth, with zero drift and ATE."""
    import dataclasses

    from vocal_jax import evaluate
    from vocal_jax.data import cache

    root, run_dir = trained_run.root, trained_run.run
    config = json.loads((run_dir / "config.json").read_text())
    names = list(dict.fromkeys(config["data"]["train_sequences"] + config["data"]["test_sequences"]))
    real_load = evaluate.load_run

    def load_perfect(*args, **kwargs):
        run = real_load(*args, **kwargs)
        # True labels from the ground-truth poses, looked up by the flow the batch carries.
        truth = {}
        for name in names:
            flows, _ = cache.load_sequence(config["data"]["cache"], name)
            labels = geometry.relative_6dof(kitti.open_sequence(root, name).poses)
            for f, y in zip(flows, labels):
                truth[np.asarray(f, np.float16).tobytes()] = (y - run.meta.label_mean) / run.meta.label_std
        assert len(truth) == sum(len(cache.load_sequence(config["data"]["cache"], n)[1]) for n in names), "flows must be distinct"

        def predict(variables, x):
            features, _ = run.predict(variables, x)
            rows = np.asarray(x).astype(np.float16)
            return features, np.stack([truth[r.tobytes()] for r in rows], axis=1)  # (6, B) float64

        return dataclasses.replace(run, predict=predict)

    monkeypatch.setattr(evaluate, "load_run", load_perfect)
    out = tmp_path / "perfect"
    saved = evaluate.evaluate_run(run_dir, out=out, classical=False, progress=False)
    gt = kitti.open_sequence(root, "02").poses
    est = kitti.read_poses(out / "poses" / "02.txt")
    np.testing.assert_allclose(est, geometry.chain(geometry.se3_from_6dof(geometry.relative_6dof(gt))), rtol=1e-9, atol=1e-9)
    # The ground truth itself to 1e-7 m: its file keeps 10 digits, so its rotations are orthonormal
    # to ~1e-10 only, and chaining its relative motions drifts from it (up to 6e-8 m over 149).
    np.testing.assert_allclose(est, gt, rtol=0, atol=1e-7)
    drift = saved["kitti"]["02"]
    assert drift["segments"] > 0 and drift["t_rel"] < 1e-4 and drift["r_rel"] < 1e-4
    assert saved["ate"]["02"]["se3"] < 1e-6 and saved["ate"]["02"]["sim3"] < 1e-6
    # ATE against an independent alignment, where it is not zero: the constant-mean baseline.
    const = saved["baselines"]["constant_mean"]["ate"]["02"]["se3"]
    assert const > 0.1
    assert const == pytest.approx(_ate_by_kabsch(gt, baselines.constant_motion(np.mean(
        np.concatenate([geometry.relative_6dof(kitti.open_sequence(root, n).poses) for n in ("00", "01")]), axis=0), len(gt) - 1)), rel=1e-6)
