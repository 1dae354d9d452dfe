"""``vocal-jax eval``: trajectories, KITTI drift, feature rankings, baselines, figures, report.

Two modes:

- ``evaluate_run(RUN_DIR)``: predict → score → report. The flows of the test sequences come
  from the flow cache (the run's own, or for a foreign ``--data`` root, ``OUT/flow_cache`` or
  ``--cache``: never inside the data root); the prediction is :mod:`vocal_jax.predict`'s
  (``OUT/poses/NN.txt``, ``.tum``, ``_motion.csv``); then the trajectories are scored with the
  devkit's drift (and where it is made: the drift again with the true heading or forward motion),
  per-pair errors (any clip length, and by turn rate), ATE and RPE, beside two
  baselines (the classical one read back from the flow cache where it was kept), and the
  features are ranked against the ground truth (paper Table 1) along the principal directions
  the checkpoint stores (fitted on training pairs).
- ``score_results(RESULTS, GT)``: score any KITTI-format results folder against ground truth.

Both write ``OUT/metrics.json``, ``OUT/report.md`` and ``OUT/figures/*.png``
(:mod:`vocal_jax.report`, :mod:`vocal_jax.plots`).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np

from vocal_jax import DOF_NAMES, baselines, metrics, pair_errors, plots, ranking, report
from vocal_jax.data import cache, kitti, pipeline
from vocal_jax.synth import dataset
from vocal_jax.predict import LoadedRun, Trajectory, load_run, predict_trajectory, write_sequence
from vocal_jax.progress import bar as progress_bar
from vocal_jax.workdir import check_output_dir
from vocal_jax.workers import WorkerPool

def _score(gt: np.ndarray, est: np.ndarray) -> tuple[metrics.SegmentErrors, dict[str, Any]]:
    seg = metrics.segment_errors(gt, est)
    return seg, {"kitti": metrics.drift_summary(seg), "ate": _safe_ate(gt, est)}


def evaluate_run(
    run_dir: str | Path,
    *,
    data_root: str | Path | None = None,
    cache_dir: str | Path | None = None,
    sequences: list[str] | None = None,
    out: str | Path | None = None,
    step: str | int = "best",
    classical: bool = True,
    mirror_average: bool = False,
    median: int = 1,
    pitch: float = 0.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a trained run on its test sequences (or ``sequences``); see the module docstring.

    Args:
      run_dir: a run folder of ``vocal-jax train``.
      data_root: a KITTI-layout root holding the sequences (default: the run's ``data.root``);
        it needs only the evaluated sequences.
      cache_dir: their flow cache (default: the run's ``data.cache``; ``OUT/flow_cache`` for a
        foreign root).
      sequences: default: the run's test sequences.
      out: output folder (default ``RUN_DIR/eval``).
      step: ``"best"``, ``"latest"`` or a step number.
      classical: also run the classical VO baseline.
      mirror_average: average each pair's motion with its mirrored window's (docs/conventions.md
        §9; off: the paper's prediction).
      median: each pair's motion the median of this many pairs centred on it, an odd number
        (docs/conventions.md §9; 1: none, the paper's prediction).
      pitch: radians the sequences' camera looks below the direction of travel, relative to
        the model's camera (docs/conventions.md §3; 0: the same mount): their frames are turned
        to the model's mount before the flow, and its motions turned back.
      progress: progress bars.

    Returns:
      The metrics written to ``OUT/metrics.json``.
    """
    run = load_run(run_dir, step=step, mirror_average=mirror_average, median=median)
    c = run.config
    out = Path(out or Path(run_dir) / "eval")
    own_root = Path(c.data.root).expanduser()
    root = Path(data_root).expanduser() if data_root else own_root
    check_output_dir(out, inputs=[root])  # before any work: never over the data it reads
    foreign = root.resolve() != own_root.resolve()
    cache_path = Path(cache_dir or (out / "flow_cache" if foreign else c.data.cache)).expanduser()
    names = list(sequences or c.data.test_sequences)
    opened = {name: kitti.open_sequence(root, name) for name in names}  # checked before any work
    with WorkerPool(c.data.prepare_workers) as pool:
        cache.prepare(root, cache_path, names, window=run.window, workers=pool, progress=progress, camera=run.meta.camera, pitch=pitch)
        vo = _classical(pool, opened, cache_path) if classical else None
        results = _evaluate_sequences(run, run_dir, root, own_root, cache_path, opened, vo, step=step, out=out, pitch=pitch, progress=progress)
    return results


def _classical(pool: WorkerPool, opened: dict[str, kitti.KittiSequence], cache_path: Path) -> Iterator[tuple[np.ndarray, dict]]:
    """The classical baseline of each sequence in turn: read from its flow-cache folder where it
    was computed from the same frames, else computed (and kept there)."""
    keys = {n: baselines.classical_key(seq.images, seq.intrinsics, seq.poses) for n, seq in opened.items()}
    kept = {n: baselines.load_classical(cache_path / n / baselines.CLASSICAL_FILE, keys[n]) for n in opened}
    # The rest (two thirds of eval's CPU time) runs on the workers, one OpenCV thread per
    # sequence, while the model predicts here, instead of after it.
    todo = [n for n in opened if kept[n] is None]
    computed = pool.started(partial(baselines.classical_vo_files, [str(p) for p in opened[n].images], opened[n].intrinsics, opened[n].poses)
                            for n in todo)  # started now, not when the first result is asked for

    def in_order() -> Iterator[tuple[np.ndarray, dict]]:
        for n in opened:
            if kept[n] is None:
                poses, info = next(computed)
                try:
                    baselines.save_classical(cache_path / n / baselines.CLASSICAL_FILE, keys[n], poses, info)
                except OSError as e:  # a read-only cache: the next eval computes it again, nothing is lost
                    print(f"note: the classical baseline of {n} is not kept ({e})", file=sys.stderr)
                kept[n] = (poses, info)
            yield kept[n]

    return in_order()


def _evaluate_sequences(
    run: LoadedRun, run_dir: str | Path, root: Path, own_root: Path, cache_path: Path, opened: dict[str, kitti.KittiSequence],
    vo: Iterator[tuple[np.ndarray, dict]] | None, *, step: str | int, out: Path, pitch: float, progress: bool,
) -> dict[str, Any]:
    """:func:`evaluate_run` once the flow is cached: ``vo`` yields the classical baseline of
    each sequence in turn (None: no classical baseline)."""
    c, names, classical = run.config, list(opened), vo is not None
    meta = run.meta
    directions = [(meta.ranking_mean[h], meta.ranking_direction[h]) for h in range(len(DOF_NAMES))]

    results: dict[str, Any] = {"checkpoint": {"run": str(run_dir), "step": run.step, "mirror_average": run.mirror_average, "median": run.median}, "kitti": {}, "pairs": {}, "ate": {}, "rpe": {}, "ranking": {}}
    methods: dict[str, dict[str, Any]] = {m: {"kitti": {}, "pairs": {}, "ate": {}} for m in (("classical", "constant_mean") if classical else ("constant_mean",))}
    segments: dict[str, list] = {"vocal": [], **{m: [] for m in methods}}
    pairs: dict[str, list[pair_errors.PairErrors]] = {method: [] for method in segments}
    sources: dict[str, dict[str, metrics.SegmentErrors]] = {v: {} for v in metrics.DRIFT_SOURCES}
    # The frames were turned to the model's mount (cache.prepare); its motions come back in the
    # sequences' camera axes. The rotation depends on the two mounts only, so it is one for all.
    footage_mount = dataclasses.replace(meta.camera, pitch=meta.camera.pitch + pitch)
    rotation = footage_mount.rotation_to(meta.camera) if pitch else None
    for name in progress_bar(names, desc="eval", unit="seq", enabled=progress):
        seq = opened[name]
        trajectory = predict_trajectory(run, pipeline.eval_batches(cache_path, name, batch_size=run.batch_size), rotation=rotation)
        times = seq.times if seq.times is not None else np.arange(len(seq)) / 10.0
        write_sequence(out / "poses", name, trajectory, times)
        estimates = _baselines(run, seq, trajectory, methods, vo)
        for method, est in estimates.items():
            seg, scores = _score(seq.poses, est)
            segments[method].append(seg)
            pairs[method].append(pair_errors.pair_errors(seq.poses, est))
            target = results if method == "vocal" else methods[method]
            target["kitti"][name], target["ate"][name] = scores["kitti"], scores["ate"]
            target["pairs"][name] = pair_errors.pair_summary(pairs[method][-1])
        results["rpe"][name] = metrics.relative_pose_error(seq.poses, trajectory.poses)
        for variant, dofs in metrics.DRIFT_SOURCES.items():
            sources[variant][name] = metrics.segment_errors(seq.poses, metrics.with_truth(seq.poses, trajectory.poses, dofs))
        rows = trajectory.rows
        results["ranking"][name] = {
            dof: ranking.rank_correlations(rows["features"][h], rows["labels"][:, h], *directions[h]) for h, dof in enumerate(DOF_NAMES)
        }
        _figures(out / "figures", name, seq.poses, estimates, trajectory)
    results["kitti"]["all"] = metrics.drift_summary(segments["vocal"])
    results["pairs"]["all"] = pair_errors.pair_summary(pairs["vocal"])
    results["pairs_by_turn"] = pair_errors.by_turn(pairs["vocal"])
    results["drift_sources"] = {
        variant: {"all": metrics.drift_summary(list(per_seq.values())), **{n: metrics.drift_summary(seg) for n, seg in per_seq.items()}}
        for variant, per_seq in sources.items()
    }
    for method in methods:
        methods[method]["kitti"]["all"] = metrics.drift_summary(segments[method])
        methods[method]["pairs"]["all"] = pair_errors.pair_summary(pairs[method])
        methods[method]["pairs_by_turn"] = pair_errors.by_turn(pairs[method])
    results["baselines"] = methods
    by_world = world_groups(c, own_root, root, names, segments)
    if by_world is not None:
        results["by_world"] = by_world
    summaries = {"VOCAL": results["kitti"]["all"], **{report.METHOD_NAMES[m]: methods[m]["kitti"]["all"] for m in methods}}
    plots.drift_vs_length(summaries, out / "figures" / "drift_vs_length.png")
    plots.drift_vs_speed(summaries, out / "figures" / "drift_vs_speed.png")
    notes = [f"Checkpoint: step {run.step} of {run_dir} ({'lowest validation loss' if step == 'best' else step}).", f"Sequences from {root}."]
    if run.mirror_average:
        notes.append("Each pair's motion is the mean of the model's on its flow window and, mirrored back, on the mirrored window (mirror average).")
    if run.median > 1:
        notes.append(f"Each pair's motion is the median of the {run.median} pairs centred on it (temporal median).")
    if pitch:
        notes.append(f"The frames' camera looks {np.degrees(pitch):.2f}° below its direction of travel, relative to the model's camera "
                     "(as given): frames turned to the model's mount before the flow, motions turned back.")
    if set(c.data.val_sequences) & set(names):
        notes.append(f"The checkpoint was selected on validation sequences {', '.join(c.data.val_sequences)}, which are also test sequences here.")
    notes.append(f"Feature-ranking principal directions: fitted on {meta.ranking_pairs} training pairs when the checkpoint was saved (stored in it).")
    report.write(out, results, notes=notes)
    return results


def world_groups(c: ml_collections.ConfigDict, own_root: Path, root: Path, names: list[str], segments: dict[str, list]) -> dict[str, Any] | None:
    """Drift of the test sequences whose world family the run trained on, and of the others.

    The families come from each sequence's ``world.json`` (written by ``vocal-jax synth``);
    real footage has none, and then there are no groups (None).

    Returns:
      ``{"families": {seq: family}, "train_families": [...], "in_family": {method: summary},
      "out_of_family": {...}}`` with :func:`vocal_jax.metrics.drift_summary` summaries.
    """
    test = {n: (dataset.read_world(root, n) or {}).get("family") for n in names}
    train = sorted({(dataset.read_world(own_root, n) or {}).get("family") for n in c.data.train_sequences} - {None})
    if not train or None in test.values():
        return None
    groups: dict[str, Any] = {"families": test, "train_families": train}
    for group, inside in (("in_family", True), ("out_of_family", False)):
        picked = [i for i, n in enumerate(names) if (test[n] in train) == inside]
        if picked:
            groups[group] = {method: metrics.drift_summary([segs[i] for i in picked]) for method, segs in segments.items()}
            groups[group]["sequences"] = [names[i] for i in picked]
    return groups


def _baselines(run: LoadedRun, seq: kitti.KittiSequence, trajectory: Trajectory, methods: dict, vo: Iterator | None) -> dict[str, np.ndarray]:
    """VOCAL's poses beside the constant-mean-motion and (``vo``: this sequence's next) classical-VO baselines."""
    estimates = {"vocal": trajectory.poses, "constant_mean": baselines.constant_motion(run.meta.label_mean, len(seq) - 1)}
    if vo is not None:
        estimates["classical"], info = next(vo)
        methods["classical"].setdefault("info", {})[seq.name] = info
    return estimates


def _figures(figs: Path, name: str, gt: np.ndarray, estimates: dict[str, np.ndarray], trajectory: Trajectory) -> None:
    rows, title = trajectory.rows, f"sequence {name}"
    plots.trajectory(gt, estimates, figs / f"trajectory_{name}.png", title=title)
    plots.latent_space(rows["features"], rows["labels"], figs / f"latent_{name}.png", title=title)
    plots.predictions(trajectory.motion, rows["labels"], figs / f"predictions_{name}.png", title=title)


def _safe_ate(gt: np.ndarray, est: np.ndarray) -> dict[str, float]:
    try:
        return metrics.absolute_trajectory_error(gt, est)
    except ValueError:  # degenerate (e.g. collinear) paths: evo's alignment is undefined
        return {"se3": float("nan"), "sim3": float("nan"), "sim3_scale": float("nan")}


def score_results(results_dir: str | Path, gt_dir: str | Path, *, sequences: list[str] | None = None, out: str | Path | None = None) -> dict[str, Any]:
    """Score a KITTI-format results folder (``NN.txt``, 12 or 13 columns) against ground truth."""
    results_dir, gt_dir = Path(results_dir), Path(gt_dir)
    out = Path(out or results_dir / "eval")
    if sequences is None:
        sequences = sorted(p.stem for p in results_dir.glob("*.txt") if (gt_dir / p.name).is_file())
        if not sequences:
            raise FileNotFoundError(f"{results_dir}: no NN.txt with a matching ground-truth file in {gt_dir}")
    results: dict[str, Any] = {"kitti": {}, "pairs": {}, "ate": {}, "rpe": {}}
    segments, pairs = [], []
    for name in sequences:
        gt, est = metrics.read_pose_pair(gt_dir / f"{name}.txt", results_dir / f"{name}.txt")
        seg = metrics.segment_errors(gt, est)
        segments.append(seg)
        results["kitti"][name] = metrics.drift_summary(seg)
        pairs.append(pair_errors.pair_errors(gt, est))
        results["pairs"][name] = pair_errors.pair_summary(pairs[-1])
        results["ate"][name] = _safe_ate(gt, est)
        results["rpe"][name] = metrics.relative_pose_error(gt, est)
        plots.trajectory(gt, {"estimate": est}, out / "figures" / f"trajectory_{name}.png", title=f"sequence {name}")
    results["kitti"]["all"] = metrics.drift_summary(segments)
    results["pairs"]["all"] = pair_errors.pair_summary(pairs)
    results["pairs_by_turn"] = pair_errors.by_turn(pairs)
    plots.drift_vs_length({"estimate": results["kitti"]["all"]}, out / "figures" / "drift_vs_length.png")
    plots.drift_vs_speed({"estimate": results["kitti"]["all"]}, out / "figures" / "drift_vs_speed.png")
    report.write(out, results, notes=[f"Results: {results_dir}; ground truth: {gt_dir}."], method="estimate")
    return results
