"""The VOCAL training step: six heads (vmap) × data parallel (shard_map over a Mesh), SupRNC.

Per step, for each of the six heads (SPEC §4–§5): the global flow batch (B, S, S, 2) and its
noisy view give n = 2B features; the RNC ranking loss over ALL n (features, predictions and
labels are gathered across devices, so the loss is that of the global batch) plus λ · mean
|ŷ − y| on the head's standardised DoF; the total is the sum over heads. Batch-norm statistics
are averaged across devices, so D devices compute what one device computes on the same batch.

Everything here is a pure function of explicit pytrees (:class:`TrainState`); the run loop
(checkpoints, logging, validation) is :mod:`vocal_jax.loop`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P
from tqdm.auto import tqdm

from vocal_jax import DOF_NAMES, metrics
from vocal_jax.config import parse_size, to_json, validate
from vocal_jax.data import cache, pipeline
from vocal_jax.data.cache import load_sequence
from vocal_jax.flow import FlowWindow, augment
from vocal_jax.inference import Predict, make_predict, predict_rows, to_metric
from vocal_jax.models import VocalHead, apply_heads, compiler_options, init_heads
from vocal_jax.parallel import DATA_AXIS, global_batch, make_mesh, replicated
from vocal_jax.rnc_loss import rnc_loss
from vocal_jax.workdir import BEST_METRIC, MetricsLog, abstract_like, make_manager, prepare_run_dir, restore, save

# Below this a DoF's spread is treated as zero (tiny data sets) rather than divided by.
LABEL_STD_FLOOR = 1e-6


@flax.struct.dataclass
class TrainState:
    """Everything a step reads and writes.

    Attributes:
      step: () int32, steps taken.
      params: stacked parameters, leaves (6, …).
      batch_stats: stacked batch-norm running statistics, leaves (6, …).
      opt_state: the optax state.
      key: (2,) uint32 base PRNG key; step k draws its noise from ``fold_in(key, k)``, so
        the noise of a step depends only on the seed and the step number (exact resume).
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    key: jax.Array


def head_norms(tree: Any) -> jax.Array:
    """(H,) Euclidean norm of each head's slice of a stacked pytree."""
    leaves = jax.tree_util.tree_leaves(tree)
    sq = sum(jnp.sum(jnp.square(x.astype(jnp.float32)).reshape(x.shape[0], -1), axis=1) for x in leaves)
    return jnp.sqrt(sq)


def clip_by_head_norm(max_norm: float) -> optax.GradientTransformation:
    """Clip each head's gradient to ``max_norm`` separately: the heads are independent models."""

    def update(updates, state, params=None):
        del params
        scale = jnp.minimum(1.0, max_norm / jnp.maximum(head_norms(updates), 1e-12))
        return jax.tree.map(lambda u: u * scale.reshape((-1,) + (1,) * (u.ndim - 1)).astype(u.dtype), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_schedule(*, learning_rate: float, warmup_steps: int, total_steps: int, final_fraction: float = 0.01) -> optax.Schedule:
    """Linear warm-up from 0, then cosine decay to ``final_fraction`` of the peak at the end."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=learning_rate,
        warmup_steps=min(warmup_steps, max(total_steps - 1, 0)),
        decay_steps=max(total_steps, 1),
        end_value=learning_rate * final_fraction,
    )


def make_optimizer(schedule: optax.Schedule, *, weight_decay: float, grad_clip: float) -> optax.GradientTransformation:
    """AdamW on ``schedule``, with optional per-head gradient clipping (0: off).

    Weight decay skips biases and batch-norm scales (leaves with one axis beyond the head axis).
    """
    decay_mask = lambda params: jax.tree.map(lambda p: p.ndim > 2, params)
    adamw = optax.adamw(schedule, weight_decay=weight_decay, mask=decay_mask)
    return optax.chain(clip_by_head_norm(grad_clip), adamw) if grad_clip > 0 else adamw


def _initialiser(model: VocalHead, tx: optax.GradientTransformation, input_size: int) -> Callable[[jax.Array], TrainState]:
    def init(key: jax.Array) -> TrainState:
        init_key, step_key = jax.random.split(key)
        variables = init_heads(model, init_key, input_size)
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=variables["params"],
            batch_stats=variables["batch_stats"],
            opt_state=tx.init(variables["params"]),
            key=step_key,
        )

    return init


def abstract_train_state(model: VocalHead, tx: optax.GradientTransformation, *, input_size: int, mesh: Mesh) -> TrainState:
    """Shapes, dtypes and (replicated) shardings of the train state, computed without allocating."""
    abstract = jax.eval_shape(_initialiser(model, tx, input_size), jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated(mesh)), abstract)


def create_train_state(key: jax.Array, model: VocalHead, tx: optax.GradientTransformation, *, input_size: int, mesh: Mesh) -> TrainState:
    """Initialise the stacked model and optimizer, replicated over ``mesh``.

    Shapes come from ``jax.eval_shape`` first, so the state is allocated once, already placed.
    """
    abstract = abstract_train_state(model, tx, input_size=input_size, mesh=mesh)
    return jax.jit(_initialiser(model, tx, input_size), out_shardings=jax.tree.map(lambda x: x.sharding, abstract))(key)


def head_losses(features: jax.Array, predictions: jax.Array, labels: jax.Array, *, temperature: float, weight: float) -> dict[str, jax.Array]:
    """SupRNC per head.

    Args:
      features: (H, n, D) features of the n rows.
      predictions: (H, n) predictions of each head.
      labels: (n, H) standardised labels (column h is head h's DoF).
      temperature: RNC τ.
      weight: λ of the L1 term.

    Returns:
      ``{"rnc": (H,), "l1": (H,), "loss": (H,)}`` with loss = rnc + weight · l1.
    """
    targets = labels.T.astype(jnp.float32)
    rnc = jax.vmap(partial(rnc_loss, temperature=temperature))(features, targets)
    l1 = jnp.mean(jnp.abs(predictions - targets), axis=1)
    return {"rnc": rnc, "l1": l1, "loss": rnc + weight * l1}


def _gather_views(x: jax.Array, b: int, *, axis: int) -> jax.Array:
    """All-gather the two views separately, giving the one-device row order [flows; views]."""
    first, second = jnp.split(x, [b], axis=axis)
    gather = partial(jax.lax.all_gather, axis_name=DATA_AXIS, axis=axis, tiled=True)
    return jnp.concatenate([gather(first), gather(second)], axis=axis)


def train_step(
    state: TrainState,
    flow: jax.Array,
    view: jax.Array,
    label: jax.Array,
    *,
    model: VocalHead,
    tx: optax.GradientTransformation,
    temperature: float,
    weight: float,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimisation step on one device's shard (run inside ``shard_map``).

    Args:
      state: the replicated train state.
      flow: (b, S, S, 2) this device's flows.
      view: (b, S, S, 2) their noisy views.
      label: (b, 6) standardised labels.
      model: the head module, with ``bn_axis_name`` set to the mesh axis.
      tx: the optimizer.
      temperature: RNC τ.
      weight: λ.

    Returns:
      ``(new_state, metrics)``; a non-finite loss or gradient leaves the state unchanged and
      reports ``finite = False`` (the loop stops, naming the step and the head).
    """
    b = flow.shape[0]
    x = jnp.concatenate([flow, view])
    labels = jax.lax.all_gather(label, DATA_AXIS, axis=0, tiled=True)
    labels = jnp.concatenate([labels, labels])

    def objective(params: Any) -> tuple[jax.Array, tuple[dict, Any]]:
        variables = {"params": params, "batch_stats": state.batch_stats}
        f, p, new_stats = apply_heads(model, variables, x, train=True)
        losses = head_losses(_gather_views(f, b, axis=1), _gather_views(p, b, axis=1), labels, temperature=temperature, weight=weight)
        return jnp.sum(losses["loss"]), (losses, new_stats)

    (_, (losses, new_stats)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
    # Every device computes the same global loss, and the gradient w.r.t. the replicated
    # parameters is summed over devices: divide by their number for the true gradient.
    grads = jax.tree.map(lambda g: g / jax.lax.axis_size(DATA_AXIS), grads)
    # The losses are equal on every device; pmean states it, so the step's decisions below
    # are visibly the same everywhere (shard_map's replication check).
    losses = jax.tree.map(lambda m: jax.lax.pmean(m, DATA_AXIS), losses)
    total = jnp.sum(losses["loss"])
    norms = head_norms(grads)
    finite = jnp.all(jnp.isfinite(losses["loss"])) & jnp.all(jnp.isfinite(norms))

    def update(s: TrainState) -> TrainState:
        updates, opt_state = tx.update(grads, s.opt_state, s.params)
        return s.replace(params=optax.apply_updates(s.params, updates), batch_stats=new_stats, opt_state=opt_state)

    # A branch rather than jnp.where(finite, new, old) on every leaf: with the state donated,
    # the where form made XLA:CPU copy every Adam moment first (the update reads each old
    # moment in two fusions), 4× the cost of the update itself (benchmarks/RESULTS.md).
    new_state = jax.lax.cond(finite, update, lambda s: s, state)
    new_state = new_state.replace(step=state.step + 1)
    return new_state, {"loss": total, "head_loss": losses["loss"], "rnc": losses["rnc"], "l1": losses["l1"], "grad_norm": norms, "finite": finite}


def make_train_step(
    mesh: Mesh, model: VocalHead, tx: optax.GradientTransformation, *, temperature: float, weight: float, sigma: float
) -> Callable[[TrainState, jax.Array, jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """The jit-compiled global step ``(state, flow (B, S, S, 2), label (B, 6)) → (state, metrics)``.

    ``flow`` and ``label`` are sharded along the batch over ``mesh``; the state is replicated
    and donated. The noisy view is drawn at the global level (sharding-invariant threefry), so
    it does not depend on the number of devices. Traced once per run (checked).
    """
    local = partial(train_step, model=model.clone(bn_axis_name=DATA_AXIS), tx=tx, temperature=temperature, weight=weight)
    sharded = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(DATA_AXIS), P(DATA_AXIS), P(DATA_AXIS)), out_specs=(P(), P()))

    traces = 0

    def step(state: TrainState, flow: jax.Array, label: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
        # chex.assert_max_traces keys on the definition site, so it would also count the steps
        # of other runs in this process; this counter belongs to this step alone.
        nonlocal traces
        traces += 1
        if traces > 1:
            raise RetraceError(f"the training step is being traced again (trace {traces}): an input changed shape or dtype, e.g. flow {flow.shape} {flow.dtype}")
        view = augment(jax.random.fold_in(state.key, state.step), flow, sigma)
        return sharded(state, flow, view, label)

    return jax.jit(step, donate_argnums=0, compiler_options=compiler_options(model.lowering))


# ---------------------------------------------------------------------------------------------
# The run: data, state, loop, validation, checkpoints, logs.


class RetraceError(RuntimeError):
    """The jitted step was traced a second time (a recompile that would cost minutes on GPU)."""


class NonFiniteError(FloatingPointError):
    """Training produced a non-finite loss or gradient; the last good checkpoint is kept."""


def _sync(name: str) -> None:
    """Wait for every process (multi-host: the primary prepares data for all)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def label_statistics(cache_dir: Path, sequences: Sequence[str], fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-DoF mean and std of the training pairs (the same nested subset the loader reads)."""
    labels = np.concatenate([load_sequence(cache_dir, n)[1] for n in sequences])
    labels = labels[pipeline.nested_subset(len(labels), fraction)]
    # A DoF that never varies (possible on tiny data) must not divide by zero.
    return labels.mean(axis=0), np.maximum(labels.std(axis=0), LABEL_STD_FLOOR)


def _spread(n: int, k: int) -> np.ndarray:
    """k indices evenly spread over range(n) (all of them when k >= n)."""
    return np.arange(n) if k >= n else np.linspace(0, n - 1, k).round().astype(np.int64)


def validate_model(
    predict: Predict,
    variables: Any,
    mesh: Mesh,
    *,
    fit: Callable[[], Any],
    val: Callable[[], Any],
    label_mean: np.ndarray,
    label_std: np.ndarray,
    temperature: float,
    weight: float,
    sigma: float,
    seed: int,
) -> dict[str, float]:
    """Validation on held-out pairs: SupRNC, mean |error| per DoF, PC-1 Spearman per DoF.

    The loss uses the training loss's two views (noise seeded, so it is comparable across
    steps) over all validation pairs at once. The first principal component is fitted on
    training pairs' features (SPEC §6). ``mae_mean/…`` is the error of always predicting the
    training mean, the bar a model must clear.
    """
    fitted = predict_rows(predict, variables, mesh, fit())
    rows = predict_rows(predict, variables, mesh, val(), noise=(seed, sigma))
    labels = rows["labels"]
    std_labels = (labels - label_mean) / label_std
    losses = head_losses(
        np.concatenate([rows["features"], rows["view_features"]], axis=1),
        np.concatenate([rows["predictions"], rows["view_predictions"]], axis=1),
        np.concatenate([std_labels, std_labels]),
        temperature=temperature,
        weight=weight,
    )
    error = np.abs(to_metric(rows["predictions"], label_mean, label_std) - labels)
    out = {"val_loss": float(jnp.sum(losses["loss"]))}
    for h, name in enumerate(DOF_NAMES):
        mean, direction = metrics.fit_principal_direction(fitted["features"][h], fitted["labels"][:, h])
        out[f"val/loss/{name}"] = float(losses["loss"][h])
        out[f"val/mae/{name}"] = float(error[:, h].mean())
        out[f"val/mae_mean/{name}"] = float(np.abs(labels[:, h] - label_mean[h]).mean())
        out[f"val/spearman/{name}"] = metrics.rank_correlations(rows["features"][h], labels[:, h], mean, direction)["spearman"]
    return out


def build_model(config: ml_collections.ConfigDict) -> tuple[VocalHead, optax.Schedule, optax.GradientTransformation]:
    """The head module, learning-rate schedule and optimizer that ``config`` describes."""
    model = VocalHead(config.model.width, decoder=tuple(config.model.decoder), dtype=jnp.dtype(config.model.dtype))
    schedule = make_schedule(learning_rate=config.train.learning_rate, warmup_steps=config.train.warmup_steps, total_steps=config.train.steps)
    return model, schedule, make_optimizer(schedule, weight_decay=config.train.weight_decay, grad_clip=config.train.grad_clip)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path, *, restart: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train VOCAL as ``config`` says, in the run folder ``workdir``; resume if it holds a run.

    The config is read here, once; everything below receives plain values.

    Returns:
      The last logged training metrics and the last validation metrics.

    Raises:
      ConfigError: invalid config (before anything is computed or compiled).
      RunDirError: ``workdir`` holds a run of another config.
      NonFiniteError: a non-finite loss or gradient (naming the step and the head).
    """
    mesh = make_mesh()
    validate(config, device_count=mesh.size)
    workdir, primary = Path(workdir), jax.process_index() == 0
    seed = int(config.seed)
    root, cache_dir = Path(config.data.root).expanduser(), Path(config.data.cache).expanduser()
    train_names, val_names = tuple(config.data.train_sequences), tuple(config.data.val_sequences)
    fraction = float(config.data.train_fraction)
    spec = FlowWindow(config.data.flow_mode, config.data.crop, config.model.input_size)
    synth = config.data.synthetic
    synthetic = cache.SynthOptions(synth.frames, parse_size(synth.size), synth.seed) if synth.enabled else None
    steps, batch_size, log_every = config.train.steps, config.train.batch_size, config.train.log_every
    checkpoint_every, eval_every = config.train.checkpoint_every, config.train.eval_every
    temperature, weight, sigma = config.loss.temperature, config.loss.weight, config.loss.augment_sigma
    eval_batch = config.eval.batch_size
    model, schedule, tx = build_model(config)
    config_json = to_json(config)

    all_names = tuple(dict.fromkeys(train_names + val_names + tuple(config.data.test_sequences)))
    if primary:
        cache.ensure_data(root, cache_dir, all_names, synthetic=synthetic, spec=spec, workers=config.data.prepare_workers, progress=progress)
        resume = prepare_run_dir(workdir, config_json, restart=restart)
    _sync("data")
    if not primary:
        resume = (workdir / "checkpoints").is_dir()
    label_mean, label_std = label_statistics(cache_dir, train_names, fraction)
    dataset = pipeline.train_dataset(
        cache_dir, train_names, batch_size=batch_size, seed=seed, fraction=fraction,
        process_index=jax.process_index(), process_count=jax.process_count(),
    )
    state = create_train_state(jax.random.PRNGKey(seed), model, tx, input_size=spec.size, mesh=mesh)
    manager = make_manager(workdir, keep=config.train.keep_checkpoints)
    iterator = pipeline.train_iterator(dataset, workers=config.data.loader_workers)
    start = 0
    if resume and manager.latest_step() is not None:
        start = manager.latest_step()
        state, loader_state, _ = restore(manager, start, abstract_like(state))
        iterator.set_state(loader_state)
    log = MetricsLog(workdir, enabled=primary, start=start)
    meta = {"label_mean": label_mean.tolist(), "label_std": label_std.tolist(), "config": json.loads(config_json), "dof": list(DOF_NAMES)}
    step_fn = make_train_step(mesh, model, tx, temperature=temperature, weight=weight, sigma=sigma)
    predict = make_predict(mesh, model)
    fit_idx = _spread(pipeline.sequence_length(cache_dir, train_names), config.train.pca_fit_pairs)
    val_idx = _spread(pipeline.sequence_length(cache_dir, val_names), config.train.val_pairs) if val_names else None
    fit = partial(pipeline.fixed_batches, cache_dir, train_names, fit_idx, batch_size=eval_batch)
    val = partial(pipeline.fixed_batches, cache_dir, val_names, val_idx, batch_size=eval_batch) if val_names else None

    last: dict[str, Any] = {}
    pending: tuple[int, dict] | None = None
    bar = tqdm(total=steps, initial=start, unit="step", desc="train", disable=not (progress and primary), dynamic_ncols=True)

    def settle() -> None:
        nonlocal pending, last
        if pending is None:
            return
        done, m = pending
        pending = None
        m = jax.device_get(m)
        if not bool(m["finite"]):
            manager.wait_until_finished()
            bad = [DOF_NAMES[h] for h in range(len(DOF_NAMES)) if not (np.isfinite(m["head_loss"][h]) and np.isfinite(m["grad_norm"][h]))]
            raise NonFiniteError(
                f"step {done}: non-finite loss or gradient in head(s) {', '.join(bad)}; training stopped, "
                f"the last good checkpoint (step {manager.latest_step()}) is kept in {workdir / 'checkpoints'}"
            )
        if done % log_every == 0 or done == steps:
            rate = bar.format_dict.get("rate")
            last = log.train(done, m, rate=rate, batch_size=batch_size, lr=float(schedule(done)))
            samples = f"{rate * batch_size:.0f} samples/s " if rate else ""
            bar.set_postfix_str(samples + " ".join(f"{k}={m['head_loss'][h]:.3f}" for h, k in enumerate(DOF_NAMES)))

    try:
        for step in range(start, steps):
            batch = next(iterator)
            flow, label = global_batch(mesh, batch["flow"], ((batch["label"] - label_mean) / label_std).astype(np.float32))
            state, step_metrics = step_fn(state, flow, label)
            settle()  # the previous step's metrics, read while this step runs
            pending = (step + 1, step_metrics)
            bar.update(1)
            done = step + 1
            evaluate_now = val is not None and (done % eval_every == 0 or done == steps)
            if evaluate_now or done % checkpoint_every == 0 or done == steps:
                settle()
                scores = None
                if evaluate_now:
                    variables = {"params": state.params, "batch_stats": state.batch_stats}
                    scores = validate_model(
                        predict, variables, mesh, fit=fit, val=val, label_mean=label_mean, label_std=label_std,
                        temperature=temperature, weight=weight, sigma=sigma, seed=seed,
                    )
                    last.update(log.validation(done, scores))
                save(manager, done, state, loader=iterator.get_state(), meta={**meta, "step": done},
                     metrics={BEST_METRIC: scores["val_loss"]} if scores else None)
                log.plot()
        settle()
    finally:
        bar.close()
        manager.wait_until_finished()
        manager.close()
        if hasattr(iterator, "close"):
            iterator.close()
    _sync("done")  # leave together: a process that exits early fails the cluster's shutdown
    return last
