"""The training run: data, state, the step loop, validation, checkpoints and logs.

:func:`train_and_evaluate` is the one entry point (``vocal-jax train``): it reads the config
once, at its top, and hands plain values to everything below. The step itself is the pure
function of :mod:`vocal_jax.train`; the run folder is :mod:`vocal_jax.workdir`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vocal_jax import DOF_NAMES, lowering
from vocal_jax.config import ConfigError, check_devices, flow_window, loss_weights, parse_size, synthetic_worlds, to_json, validate
from vocal_jax.data import cache, kitti, pipeline
from vocal_jax.flow import Camera, FarnebackParams, FlowWindow
from vocal_jax.inference import Predict, make_predict, predict_rows
from vocal_jax.parallel import DATA_AXIS, global_batch, make_mesh, sync_processes
from vocal_jax.progress import bar as progress_bar
from vocal_jax.ranking import fit_principal_direction, rank_correlations
from vocal_jax.state import TrainState, abstract_train_state, build_model, create_train_state
from vocal_jax.synth.dataset import RenderOptions, centred_window, ensure_rendered, kitti_intrinsics
from vocal_jax.train import StepFn, head_losses, make_train_step
from vocal_jax.workers import WorkerPool
from vocal_jax.checkpoints import BEST_METRIC, Meta, abstract_like, finish, make_manager, restore_latest_intact, save
from vocal_jax.workdir import MetricsLog, RunLock, check_run_dir, prepare_run_dir


class NonFiniteError(FloatingPointError):
    """Training produced a non-finite loss or gradient; the last good checkpoint is kept."""


def fit_ranking(predict: Predict, variables: Any, mesh: Mesh, fit: Callable[[], Any]) -> tuple[np.ndarray, np.ndarray]:
    """Per head, the mean and first principal direction of training pairs' features (docs/conventions.md §7).

    Returns:
      ``(mean (6, D), direction (6, D))``; stored with each checkpoint, so that evaluation
      never needs the training data again.
    """
    fitted = predict_rows(predict, variables, mesh, fit())
    pairs = [fit_principal_direction(fitted["features"][h], fitted["labels"][:, h]) for h in range(len(DOF_NAMES))]
    return np.stack([m for m, _ in pairs]), np.stack([d for _, d in pairs])


def validate_model(
    predict: Predict,
    variables: Any,
    mesh: Mesh,
    *,
    ranking: tuple[np.ndarray, np.ndarray],
    val: Callable[[], Any],
    labels: pipeline.LabelScale,
    temperature: float,
    weight: float | tuple[float, ...],
    sigma: float,
    seed: int,
) -> dict[str, float]:
    """Validation on held-out pairs: SupRNC, mean |error| per DoF, PC-1 Spearman per DoF.

    The loss uses the training loss's two views (noise seeded, so it is comparable across
    steps) over all validation pairs at once. ``ranking`` is :func:`fit_ranking`'s, fitted on
    training pairs. ``mae_mean/…`` is the error of always predicting the training mean, the
    bar a model must clear.
    """
    rows = predict_rows(predict, variables, mesh, val(), noise=(seed, sigma))
    truth = rows["labels"]
    std_labels = labels.standardize(truth)
    losses = head_losses(
        np.concatenate([rows["features"], rows["view_features"]], axis=1),
        np.concatenate([rows["predictions"], rows["view_predictions"]], axis=1),
        np.concatenate([std_labels, std_labels]),
        temperature=temperature,
        weight=weight,
    )
    error = np.abs(labels.to_metric(rows["predictions"]) - truth)
    out = {"val_loss": float(jnp.sum(losses["loss"]))}
    for h, name in enumerate(DOF_NAMES):
        out[f"val/loss/{name}"] = float(losses["loss"][h])
        out[f"val/mae/{name}"] = float(error[:, h].mean())
        out[f"val/mae_mean/{name}"] = float(np.abs(truth[:, h] - labels.mean[h]).mean())
        out[f"val/spearman/{name}"] = rank_correlations(rows["features"][h], truth[:, h], ranking[0][h], ranking[1][h])["spearman"]
    return out


COMPILE_THREAD = "vocal-jax-compile"


def compiling() -> bool:
    """Whether a :class:`CompileAhead` thread is still compiling (a run stopped before its first step)."""
    return any(t.name == COMPILE_THREAD and t.is_alive() for t in threading.enumerate())


class CompileAhead:
    """Compiles the training step and the prediction program on a background thread.

    Started before the data is rendered and its flow computed (minutes on a first run, in
    worker processes), so that XLA's half minute of compiling on 2 cores runs beside them
    instead of before the first step (benchmarks/RESULTS.md, "First run"). Only compiles:
    nothing runs on the devices, so the processes of a multi-host run stay in step. The jitted
    functions keep what it compiled, and the step's first call finds it (no second trace).

    Args:
      step_fn: from :func:`vocal_jax.train.make_train_step`.
      predict: from :func:`vocal_jax.inference.make_predict`.
      state: the abstract train state (:func:`vocal_jax.state.abstract_train_state`).
      mesh: the device mesh.
      batch_size: the global training batch B: flow (B, S, S, 2), labels (B, 6).
      eval_batch: the global batch of validation and ranking fits.
      input_shape: (rows, columns) of the network input.
    """

    def __init__(
        self, step_fn: StepFn, predict: Predict, state: TrainState, *, mesh: Mesh, batch_size: int, eval_batch: int, input_shape: tuple[int, int],
    ) -> None:
        self.error: BaseException | None = None
        rows = NamedSharding(mesh, P(DATA_AXIS))
        flow = lambda b: jax.ShapeDtypeStruct((b, *input_shape, 2), jnp.float32, sharding=rows)  # noqa: E731
        label = jax.ShapeDtypeStruct((batch_size, len(DOF_NAMES)), jnp.float32, sharding=rows)
        variables = {"params": state.params, "batch_stats": state.batch_stats}
        programs = ((step_fn, (state, flow(batch_size), label)), (predict, (variables, flow(eval_batch))))
        # Not a daemon: one cut off by the interpreter's exit inside XLA aborts the process. The
        # console script does not wait for it after a run stopped early (cli.run).
        self.thread = threading.Thread(target=self._compile, args=(programs,), name=COMPILE_THREAD)
        self.thread.start()

    def _compile(self, programs: tuple[tuple[Any, tuple], ...]) -> None:
        try:
            for fn, args in programs:
                fn.lower(*args).compile()
        except BaseException as e:  # handed to the main thread by wait()
            self.error = e

    def wait(self) -> None:
        """Block until the programs are compiled; re-raise the compiler's error, if any."""
        self.thread.join()
        if self.error is not None:
            raise self.error


class StepMetrics:
    """Reads each step's metrics one step late, so the host never waits for the device.

    :meth:`push` hands over step k's (still running) metrics and settles step k−1's: stops the
    run on a non-finite step, logs every ``log_every`` steps, and updates the progress bar.
    """

    def __init__(
        self, *, log: MetricsLog, bar: Any, manager: ocp.CheckpointManager, workdir: Path,
        steps: int, log_every: int, batch_size: int, schedule: optax.Schedule,
    ) -> None:
        self.log, self.bar, self.manager, self.workdir = log, bar, manager, workdir
        self.steps, self.log_every, self.batch_size, self.schedule = steps, log_every, batch_size, schedule
        self.pending: tuple[int, dict] | None = None
        self.last: dict[str, Any] = {}

    def push(self, step: int, step_metrics: dict) -> None:
        """Settle the previous step, then hold ``step``'s metrics until the next call."""
        self.settle()
        self.pending = (step, step_metrics)

    def settle(self) -> None:
        """Read and act on the held metrics, if any (waits for that step to finish)."""
        if self.pending is None:
            return
        done, m = self.pending
        self.pending = None
        m = jax.device_get(m)
        if not bool(m["finite"]):
            self.manager.wait_until_finished()
            bad = [DOF_NAMES[h] for h in range(len(DOF_NAMES)) if not (np.isfinite(m["head_loss"][h]) and np.isfinite(m["grad_norm"][h]))]
            raise NonFiniteError(
                f"step {done}: non-finite loss or gradient in head(s) {', '.join(bad)}; training stopped, "
                f"the last good checkpoint (step {self.manager.latest_step()}) is kept in {self.workdir / 'checkpoints'}"
            )
        if done % self.log_every == 0 or done == self.steps:
            rate = self.bar.format_dict.get("rate")
            self.last = self.log.train(done, m, rate=rate, batch_size=self.batch_size, lr=float(self.schedule(done)))
            samples = f"{rate * self.batch_size:.0f} samples/s " if rate else ""
            self.bar.set_postfix_str(samples + " ".join(f"{k}={m['head_loss'][h]:.3f}" for h, k in enumerate(DOF_NAMES)), refresh=False)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path, *, restart: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train VOCAL as ``config`` says, in the run folder ``workdir``; resume if it holds a run.

    The config is read here, once (and by :func:`vocal_jax.state.build_model`); everything
    below receives plain values.

    Returns:
      The last logged training metrics and the last validation metrics.

    Raises:
      ConfigError: invalid config, or a batch larger than the training pairs (before any
        data is rendered, flow computed or program compiled; the batch once the flow is there).
      RunDirError: ``workdir`` is a file, unwritable, input data, holds a run of another
        config, or is being trained by another process (checked before any work); or a
        checkpoint cannot be written (naming the last good one).
      NonFiniteError: a non-finite loss or gradient (naming the step and the head).
    """
    mesh = make_mesh()
    validate(config)
    check_devices(config, device_count=mesh.size)
    workdir = Path(workdir)
    if jax.process_index() != 0:
        return _train(config, workdir, mesh, restart=restart, progress=progress)
    # The run folder is checked before any work (rendering and flow can take an hour), and
    # held by one writer: a second `train` on it would interleave checkpoints and log lines.
    inputs = [Path(config.data.root).expanduser()] if config.data.root else []
    check_run_dir(workdir, to_json(config), restart=restart, inputs=inputs)
    for key, value in (("data.cache", config.data.cache), ("data.root", config.data.root)):
        if value and Path(value).expanduser().is_file():
            raise ConfigError(f"{key} {value!r}: is a file, not a folder")
    with RunLock(workdir):
        return _train(config, workdir, mesh, restart=restart, progress=progress)


def render_options(config: ml_collections.ConfigDict) -> RenderOptions | None:
    """How ``data.synthetic`` draws the config's sequences, or None for real data.

    In the window modes the training and validation drives (``NN@K``: NN) that are not also
    test drives are rendered as the window the flow reads (:func:`vocal_jax.synth.dataset.centred_window`,
    docs/conventions.md §1); test drives keep their full frames (the classical baseline and the
    figures use them). A window is used only where the flow computed on it is the same pixels'.
    """
    synth = config.data.synthetic
    if not synth.enabled:
        return None
    size = parse_size(synth.size)
    windows: dict[str, tuple[int, int, int, int]] = {}
    window = flow_window(config)
    width, height = size
    if window.mode in ("crop", "crop_resize") and window.fits(height, width):
        step = 1 << FarnebackParams().levels
        region = window.region(height, width)
        frame_window = centred_window(size, window.crop, region, step)
        if frame_window is not None:
            left, top, w, h = frame_window
            r = window.region(h, w)
            corner = window.corner(h, w)
            if (r[0] + top, r[1] + top, r[2] + left, r[3] + left) == region and (corner[0] + top, corner[1] + left) == window.corner(height, width):
                tests = {kitti.split_skip(n)[0] for n in config.data.test_sequences}
                for name in (*config.data.train_sequences, *config.data.val_sequences):
                    base = kitti.split_skip(name)[0]
                    if base not in tests:
                        windows[base] = frame_window
    return RenderOptions(synth.frames, size, synth.seed, synthetic_worlds(config), str(synth.drives), windows)


def trained_camera(root: Path, first_train: str, synthetic: RenderOptions | None) -> Camera:
    """The camera a run trains for: the renders' full frame, or the first training sequence's
    camera (the frames of any other are resampled to it, docs/conventions.md §3)."""
    if synthetic is not None:
        return Camera.from_matrix(kitti_intrinsics(synthetic.size), synthetic.size)
    return cache.sequence_camera(kitti.open_sequence(root, first_train))


def prepare_data(
    root: Path, cache_dir: Path, names: tuple[str, ...], *, synthetic: RenderOptions | None, window: FlowWindow, workers: int, progress: bool,
    camera: Camera | None = None,
) -> None:
    """Render the synthetic sequences that are missing or drawn otherwise (when asked), then
    bring their flow cache up to date (frames resampled to ``camera``, when given), on one pool
    of worker processes."""
    if synthetic is not None:
        window.check_frames(synthetic.size, "data.synthetic.size")  # before an hour of rendering
    with WorkerPool(workers) as pool:
        if synthetic is not None:
            ensure_rendered(root, names, synthetic, workers=pool, progress=progress)
        cache.prepare(root, cache_dir, names, window=window, workers=pool, progress=progress, camera=camera)


def _check_batch(reader: pipeline.PairReader, fraction: float, batch_size: int) -> None:
    """Refuse a global batch that the training pairs cannot fill (before the run folder is claimed)."""
    names, pairs = reader.sequences, math.ceil(fraction * len(reader))
    if pairs < batch_size:
        raise ConfigError(
            f"train.batch_size = {batch_size} is larger than the {pairs} training pairs of sequences {', '.join(names)} "
            f"(data.train_fraction {fraction:g}); lower train.batch_size or add training data"
        )


def _train(config: ml_collections.ConfigDict, workdir: Path, mesh: Mesh, *, restart: bool, progress: bool) -> dict[str, Any]:
    """:func:`train_and_evaluate` once the config is valid and the run folder checked and locked."""
    primary = jax.process_index() == 0
    seed = int(config.seed)
    root, cache_dir = Path(config.data.root).expanduser(), Path(config.data.cache).expanduser()
    train_names, val_names = tuple(config.data.train_sequences), tuple(config.data.val_sequences)
    fraction = float(config.data.train_fraction)
    window = flow_window(config)
    all_names = tuple(dict.fromkeys(train_names + val_names + tuple(config.data.test_sequences)))
    synthetic = render_options(config)
    steps, batch_size, log_every = config.train.steps, config.train.batch_size, config.train.log_every
    checkpoint_every, eval_every = config.train.checkpoint_every, config.train.eval_every
    temperature, weight, sigma = config.loss.temperature, loss_weights(config), config.loss.augment_sigma
    eval_batch, fit_pairs, val_pairs = config.eval.batch_size, config.train.pca_fit_pairs, config.train.val_pairs
    kernels = lowering.for_backend()
    model, schedule, tx = build_model(config, kernels)
    config_json = to_json(config)
    step_fn = make_train_step(mesh, model, tx, kernels=kernels, temperature=temperature, weight=weight, sigma=sigma)
    predict = make_predict(mesh, model, kernels=kernels)
    abstract = abstract_train_state(model, tx, input_size=window.shape, mesh=mesh)
    ahead = CompileAhead(step_fn, predict, abstract, mesh=mesh, batch_size=batch_size, eval_batch=eval_batch, input_shape=window.shape)

    if primary:
        camera = trained_camera(root, train_names[0], synthetic)
        prepare_data(root, cache_dir, all_names, synthetic=synthetic, window=window, workers=config.data.prepare_workers, progress=progress, camera=camera)
        train_reader = pipeline.PairReader(str(cache_dir), train_names)
        _check_batch(train_reader, fraction, batch_size)
        resume = prepare_run_dir(workdir, config_json, restart=restart)
    sync_processes("data")
    if not primary:
        resume = (workdir / "checkpoints").is_dir()
        camera = trained_camera(root, train_names[0], synthetic)
        train_reader = pipeline.PairReader(str(cache_dir), train_names)
    labels = pipeline.LabelScale.fit(train_reader, fraction)
    dataset = pipeline.train_dataset(
        train_reader, batch_size=batch_size, seed=seed, fraction=fraction,
        process_index=jax.process_index(), process_count=jax.process_count(), mirror=float(config.data.mirror),
        speed_scale=float(config.data.speed_scale), flow_dropout=float(config.data.flow_dropout),
        road_shortfall=float(config.data.road_shortfall),
    )
    state = create_train_state(
        jax.random.PRNGKey(seed), model, tx, input_size=window.shape, mesh=mesh, compiler_options=kernels.init_compiler_options, abstract=abstract
    )
    manager = make_manager(workdir, keep=config.train.keep_checkpoints)
    iterator = pipeline.train_iterator(dataset, workers=config.data.loader_workers)
    start = 0
    # A damaged latest checkpoint (deleted or truncated files) falls back to the newest intact one.
    restored = restore_latest_intact(manager, abstract_like(state), set_aside=primary) if resume else None
    if restored is not None:
        start, state, loader_state, _ = restored
        iterator.set_state(loader_state)
    log = MetricsLog(workdir, enabled=primary, start=start)
    fit_idx = pipeline.spread_indices(len(train_reader), fit_pairs)
    fit = partial(pipeline.fixed_batches, train_reader, fit_idx, batch_size=eval_batch)
    val = None
    if val_names:
        val_reader = pipeline.PairReader(str(cache_dir), val_names)
        val = partial(pipeline.fixed_batches, val_reader, pipeline.spread_indices(len(val_reader), val_pairs), batch_size=eval_batch)

    ahead.wait()
    bar = progress_bar(total=steps, initial=start, unit="step", desc="train", enabled=progress and primary)
    tracker = StepMetrics(log=log, bar=bar, manager=manager, workdir=workdir, steps=steps, log_every=log_every, batch_size=batch_size, schedule=schedule)
    failed = True
    try:
        for step in range(start, steps):
            batch = next(iterator)
            flow, label = global_batch(mesh, batch["flow"], labels.standardize(batch["label"]))
            state, step_metrics = step_fn(state, flow, label)
            tracker.push(step + 1, step_metrics)  # settles the previous step while this one runs
            bar.update(1)
            done = step + 1
            evaluate_now = val is not None and (done % eval_every == 0 or done == steps)
            if evaluate_now or done % checkpoint_every == 0 or done == steps:
                tracker.settle()
                scores = None
                variables = {"params": state.params, "batch_stats": state.batch_stats}
                ranking = fit_ranking(predict, variables, mesh, fit)
                if evaluate_now:
                    scores = validate_model(
                        predict, variables, mesh, ranking=ranking, val=val, labels=labels,
                        temperature=temperature, weight=weight, sigma=sigma, seed=seed,
                    )
                    tracker.last.update(log.validation(done, scores))
                meta = Meta(step=done, label_mean=labels.mean, label_std=labels.std, ranking_mean=ranking[0], ranking_direction=ranking[1],
                            ranking_pairs=len(fit_idx), camera=camera)
                save(manager, done, state, loader=iterator.get_state(), meta=meta, metrics={BEST_METRIC: scores["val_loss"]} if scores else None)
                log.plot()
        tracker.settle()
        failed = False
    finally:
        bar.close()
        try:
            finish(manager, quiet=failed)  # when failed, an error is on its way up: do not hide it
        finally:
            if hasattr(iterator, "close"):
                iterator.close()
    sync_processes("done")  # leave together: a process that exits early fails the cluster's shutdown
    return tracker.last
