"""``vocal-jax eval``: trajectories, KITTI drift, feature rankings, baselines, figures, report.

Two modes:

- ``evaluate_run(RUN_DIR)``: load a checkpoint (best by validation loss, or a given step),
  predict every pair of the test sequences on all devices, map the predictions back to metres
  and radians with the training split's label statistics, chain them from the identity and
  write ``OUT/poses/NN.txt`` (KITTI format, one line per frame, the first the identity); then
  score them, the two baselines, and the features' rankings (paper Table 1).
- ``score_results(RESULTS, GT)``: score any KITTI-format results folder against ground truth.

Both write ``OUT/metrics.json``, ``OUT/report.md`` and ``OUT/figures/*.png``
(:mod:`vocal_jax.report`, :mod:`vocal_jax.plots`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np

from vocal_jax import DOF_NAMES, baselines, geometry, lowering, metrics, plots, report
from vocal_jax.data import cache, kitti, pipeline
from vocal_jax.flow import FlowWindow
from vocal_jax.inference import make_predict, predict_rows, to_metric
from vocal_jax.parallel import make_mesh
from vocal_jax.progress import bar as progress_bar
from vocal_jax.state import abstract_train_state, build_model
from vocal_jax.workdir import choose_step, make_manager, restore


@dataclasses.dataclass
class LoadedRun:
    """A trained model ready to predict."""

    config: ml_collections.ConfigDict
    step: int
    variables: dict[str, Any]
    label_mean: np.ndarray
    label_std: np.ndarray
    predict: Any
    mesh: Any


def load_run(run_dir: str | Path, *, step: str | int = "best") -> LoadedRun:
    """Rebuild the model of ``RUN_DIR/config.json`` and restore a checkpoint's variables."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: not a vocal-jax run folder (no config.json)")
    config = ml_collections.ConfigDict(json.loads(config_path.read_text()))
    manager = make_manager(run_dir, keep=1, read_only=True)
    chosen = choose_step(manager, step)
    mesh = make_mesh()
    kernels = lowering.for_backend()
    model, _, tx = build_model(config, kernels)
    abstract = abstract_train_state(model, tx, input_size=config.model.input_size, mesh=mesh)
    state, _, meta = restore(manager, chosen, abstract)
    return LoadedRun(
        config=config,
        step=chosen,
        variables={"params": state.params, "batch_stats": state.batch_stats},
        label_mean=np.asarray(meta["label_mean"]),
        label_std=np.asarray(meta["label_std"]),
        predict=make_predict(mesh, model, kernels=kernels),
        mesh=mesh,
    )


def _batch_size(requested: int, devices: int) -> int:
    return max(devices, (requested // devices) * devices)


def evaluate_run(
    run_dir: str | Path,
    *,
    data_root: str | Path | None = None,
    cache_dir: str | Path | None = None,
    sequences: list[str] | None = None,
    out: str | Path | None = None,
    step: str | int = "best",
    fit_pairs: int | None = None,
    classical: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a trained run on its test sequences (or ``sequences``); see the module docstring.

    ``fit_pairs``: training pairs whose features fit the ranking's principal directions
    (default: the run's ``train.pca_fit_pairs``, as its validation used).

    Returns:
      The metrics written to ``OUT/metrics.json`` (default OUT: ``RUN_DIR/eval``).
    """
    run = load_run(run_dir, step=step)
    c = run.config
    root = Path(data_root or c.data.root).expanduser()
    cache_path = Path(cache_dir or (c.data.cache if data_root is None else root / "flow_cache")).expanduser()
    names = list(sequences or c.data.test_sequences)
    train_names = list(c.data.train_sequences)
    out = Path(out or Path(run_dir) / "eval")
    spec = FlowWindow(c.data.flow_mode, c.data.crop, c.model.input_size)
    cache.prepare(root, cache_path, list(dict.fromkeys(train_names + names)), spec=spec, workers=c.data.prepare_workers, progress=progress)
    batch = _batch_size(c.eval.batch_size, run.mesh.size)

    fit_idx = pipeline.spread_indices(pipeline.sequence_length(cache_path, train_names), fit_pairs or c.train.pca_fit_pairs)
    fitted = predict_rows(run.predict, run.variables, run.mesh, pipeline.fixed_batches(cache_path, train_names, fit_idx, batch_size=batch))
    directions = [metrics.fit_principal_direction(fitted["features"][h], fitted["labels"][:, h]) for h in range(len(DOF_NAMES))]

    results: dict[str, Any] = {"checkpoint": {"run": str(run_dir), "step": run.step}, "kitti": {}, "ate": {}, "rpe": {}, "ranking": {}}
    methods = {"classical": {}, "constant_mean": {}} if classical else {"constant_mean": {}}
    segments: dict[str, list] = {"vocal": [], **{m: [] for m in methods}}
    for name in progress_bar(names, desc="eval", unit="seq", enabled=progress):
        seq = kitti.open_sequence(root, name)
        rows = predict_rows(run.predict, run.variables, run.mesh, pipeline.eval_batches(cache_path, name, batch_size=batch))
        motion = to_metric(rows["predictions"], run.label_mean, run.label_std)
        poses = geometry.chain(geometry.se3_from_6dof(motion))
        kitti.write_poses(out / "poses" / f"{name}.txt", poses)
        estimates = {"vocal": poses, "constant_mean": baselines.constant_motion(run.label_mean, len(poses) - 1)}
        if classical:
            frames = (kitti.read_image(p) for p in seq.images)
            estimates["classical"], info = baselines.classical_vo(frames, seq.intrinsics, seq.poses)
            methods["classical"].setdefault("info", {})[name] = info
        for method, est in estimates.items():
            seg = metrics.segment_errors(seq.poses, est)
            segments[method].append(seg)
            figures = metrics.drift_summary(seg)
            if method == "vocal":
                results["kitti"][name] = figures
                results["ate"][name] = _safe_ate(seq.poses, est)
                results["rpe"][name] = metrics.relative_pose_error(seq.poses, est)
            else:
                methods[method].setdefault("kitti", {})[name] = figures
                methods[method].setdefault("ate", {})[name] = _safe_ate(seq.poses, est)
        results["ranking"][name] = {
            dof: metrics.rank_correlations(rows["features"][h], rows["labels"][:, h], *directions[h]) for h, dof in enumerate(DOF_NAMES)
        }
        figs = out / "figures"
        plots.trajectory(seq.poses, estimates, figs / f"trajectory_{name}.png", title=f"sequence {name}")
        plots.latent_space(rows["features"], rows["labels"], figs / f"latent_{name}.png", title=f"sequence {name}")
        plots.predictions(motion, rows["labels"], figs / f"predictions_{name}.png", title=f"sequence {name}")
    results["kitti"]["all"] = metrics.drift_summary(segments["vocal"])
    for method in methods:
        methods[method].setdefault("kitti", {})["all"] = metrics.drift_summary(segments[method])
    results["baselines"] = methods
    plots.drift_vs_length({"VOCAL": results["kitti"]["all"], **{report.METHOD_NAMES[m]: methods[m]["kitti"]["all"] for m in methods}}, out / "figures" / "drift_vs_length.png")
    notes = [f"Checkpoint: step {run.step} of {run_dir} ({'lowest validation loss' if step == 'best' else step})."]
    if set(c.data.val_sequences) & set(names):
        notes.append(f"The checkpoint was selected on validation sequences {', '.join(c.data.val_sequences)}, which are also test sequences here.")
    report.write(out, results, notes=notes)
    return results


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
    results: dict[str, Any] = {"kitti": {}, "ate": {}, "rpe": {}}
    segments = []
    for name in sequences:
        gt, est = metrics.read_pose_pair(gt_dir / f"{name}.txt", results_dir / f"{name}.txt")
        seg = metrics.segment_errors(gt, est)
        segments.append(seg)
        results["kitti"][name] = metrics.drift_summary(seg)
        results["ate"][name] = _safe_ate(gt, est)
        results["rpe"][name] = metrics.relative_pose_error(gt, est)
        plots.trajectory(gt, {"estimate": est}, out / "figures" / f"trajectory_{name}.png", title=f"sequence {name}")
    results["kitti"]["all"] = metrics.drift_summary(segments)
    plots.drift_vs_length({"estimate": results["kitti"]["all"]}, out / "figures" / "drift_vs_length.png")
    report.write(out, results, notes=[f"Results: {results_dir}; ground truth: {gt_dir}."], method="estimate")
    return results
