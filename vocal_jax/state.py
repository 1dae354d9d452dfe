"""The train state: the stacked model's variables and its optimizer, built and placed.

What training and evaluation both need: the model and optimizer a config describes
(:func:`build_model`), the :class:`TrainState` pytree, and its shapes from ``jax.eval_shape``
before anything is allocated (:func:`abstract_train_state`: the restore target of a
checkpoint). Evaluation imports this module, never the trainer.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax
from jax.sharding import Mesh

from vocal_jax.lowering import Kernels
from vocal_jax.models import VocalHead, init_heads
from vocal_jax.parallel import replicated

# The cosine schedule ends at this fraction of the peak learning rate.
FINAL_LR_FRACTION = 0.01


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


def make_schedule(*, learning_rate: float, warmup_steps: int, total_steps: int, final_fraction: float = FINAL_LR_FRACTION) -> optax.Schedule:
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


def build_model(config: ml_collections.ConfigDict, kernels: Kernels) -> tuple[VocalHead, optax.Schedule, optax.GradientTransformation]:
    """The head module, learning-rate schedule and optimizer that ``config`` describes.

    Reads ``config.model`` and ``config.train``; ``kernels`` (:func:`vocal_jax.lowering.for_backend`)
    supplies the convolution and pool.
    """
    m, t = config.model, config.train
    model = VocalHead(
        m.width, stage_sizes=tuple(m.stage_sizes), decoder=tuple(m.decoder), dtype=jnp.dtype(m.dtype), bn_momentum=float(m.bn_momentum),
        conv=kernels.conv, pool=kernels.pool,
    )
    schedule = make_schedule(learning_rate=t.learning_rate, warmup_steps=t.warmup_steps, total_steps=t.steps)
    return model, schedule, make_optimizer(schedule, weight_decay=t.weight_decay, grad_clip=t.grad_clip)


def _initialiser(model: VocalHead, tx: optax.GradientTransformation, input_size: int | tuple[int, int]) -> Callable[[jax.Array], TrainState]:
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


def abstract_train_state(model: VocalHead, tx: optax.GradientTransformation, *, input_size: int | tuple[int, int], mesh: Mesh) -> TrainState:
    """Shapes, dtypes and (replicated) shardings of the train state, computed without allocating."""
    abstract = jax.eval_shape(_initialiser(model, tx, input_size), jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated(mesh)), abstract)


def create_train_state(
    key: jax.Array, model: VocalHead, tx: optax.GradientTransformation, *, input_size: int | tuple[int, int], mesh: Mesh,
    compiler_options: dict[str, str] | None = None, abstract: TrainState | None = None,
) -> TrainState:
    """Initialise the stacked model and optimizer, replicated over ``mesh``.

    Shapes come from ``jax.eval_shape`` first (or ``abstract``, :func:`abstract_train_state` of
    the same arguments, where the caller has it already), so the state is allocated once, already
    placed. ``compiler_options`` go to the initialiser's ``jax.jit`` (the kernels'
    ``init_compiler_options``, :class:`vocal_jax.lowering.Kernels`).
    """
    if abstract is None:
        abstract = abstract_train_state(model, tx, input_size=input_size, mesh=mesh)
    shardings = jax.tree.map(lambda x: x.sharding, abstract)
    return jax.jit(_initialiser(model, tx, input_size), out_shardings=shardings, compiler_options=compiler_options)(key)
