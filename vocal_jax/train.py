"""The VOCAL training step: six heads (stacked) × data parallel (shard_map over a Mesh), SupRNC.

Per step, for each of the six heads (docs/conventions.md §4–§5): the global flow batch
(B, S, S, 2) and its noisy view give n = 2B features; the RNC ranking loss over ALL n
(features, predictions and labels are gathered across devices, so the loss is that of the
global batch) plus λ · mean |ŷ − y| on the head's standardised DoF; the total is the sum over
heads. Batch-norm statistics are averaged across devices, so D devices compute what one device
computes on the same batch.

Everything here is a pure function of explicit pytrees (:class:`vocal_jax.state.TrainState`);
the run loop (data, checkpoints, logging, validation) is :mod:`vocal_jax.loop`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from vocal_jax.flow import augment
from vocal_jax.lowering import HeadStrategy, Kernels
from vocal_jax.models import VocalHead, apply_heads
from vocal_jax.parallel import DATA_AXIS
from vocal_jax.rnc_loss import sup_rnc_terms
from vocal_jax.state import TrainState, head_norms

StepFn = Callable[[TrainState, jax.Array, jax.Array], tuple[TrainState, dict[str, jax.Array]]]


class RetraceError(RuntimeError):
    """The jitted step was traced a second time (a recompile that would cost minutes on GPU)."""


def head_losses(
    features: jax.Array, predictions: jax.Array, labels: jax.Array, *, temperature: float, weight: float | Sequence[float]
) -> dict[str, jax.Array]:
    """SupRNC per head (:func:`vocal_jax.rnc_loss.sup_rnc_terms` over the head axis).

    Args:
      features: (H, n, D) features of the n rows.
      predictions: (H, n) predictions of each head.
      labels: (n, H) standardised labels (column h is head h's DoF).
      temperature: RNC τ.
      weight: λ of the L1 term: one for every head, or H values, head h's λ the h-th.

    Returns:
      ``{"rnc": (H,), "l1": (H,), "loss": (H,)}`` with loss = rnc + weight · l1.
    """
    features, predictions, labels = jnp.asarray(features), jnp.asarray(predictions), jnp.asarray(labels).T
    weights = jnp.asarray(weight, jnp.float32)
    if weights.ndim and weights.shape != features.shape[:1]:
        raise ValueError(f"one λ per head: {features.shape[0]} heads, {weights.size} weights")
    terms = lambda f, p, y, w: sup_rnc_terms(f, p, y, temperature=temperature, weight=w)  # noqa: E731
    return jax.vmap(terms)(features, predictions, labels, jnp.broadcast_to(weights, features.shape[:1]))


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
    strategy: HeadStrategy,
    temperature: float,
    weight: float | tuple[float, ...],
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimisation step on one device's shard (run inside ``shard_map``).

    Args:
      state: the replicated train state.
      flow: (b, S, S, 2) this device's flows.
      view: (b, S, S, 2) their noisy views.
      label: (b, 6) standardised labels.
      model: the head module, with ``bn_axis_name`` set to the mesh axis.
      tx: the optimizer.
      strategy: how the stacked heads run (:func:`vocal_jax.models.apply_heads`).
      temperature: RNC τ.
      weight: λ, one for every head or one per head (:func:`head_losses`).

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
        f, p, new_stats = apply_heads(model, variables, x, train=True, strategy=strategy)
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
    mesh: Mesh, model: VocalHead, tx: optax.GradientTransformation, *, kernels: Kernels, temperature: float, weight: float | tuple[float, ...], sigma: float
) -> StepFn:
    """The jit-compiled global step ``(state, flow (B, S, S, 2), label (B, 6)) → (state, metrics)``.

    ``flow`` and ``label`` are sharded along the batch over ``mesh``; the state is replicated
    and donated. The noisy view is drawn at the global level (sharding-invariant threefry), so
    it does not depend on the number of devices. ``kernels`` gives the head strategy and the
    compiler options (:func:`vocal_jax.lowering.for_backend`). Traced once per run (checked).
    """
    local = partial(
        train_step, model=model.clone(bn_axis_name=DATA_AXIS), tx=tx, strategy=kernels.strategy, temperature=temperature, weight=weight
    )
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

    return jax.jit(step, donate_argnums=0, compiler_options=kernels.compiler_options)
