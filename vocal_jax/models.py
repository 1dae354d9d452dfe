"""The VOCAL model: six ResNet-18 encoder + MLP decoder heads, stacked on a leading axis.

One head (docs/conventions.md §4) maps 2-channel flow (B, S, S, 2) to a non-negative feature
(B, 8·width) (512 at the paper's width 64: it follows a ReLU and the global average pool) and
one DoF prediction (B,). The six heads are ONE model: every parameter and batch-norm
statistic carries a leading axis of 6, and :func:`apply_heads` runs them either as one
``jax.vmap`` over that axis or as six applications unrolled in one graph (their stems, which
read the same flow, optionally as one stem six times as wide).

The convolution and the max-pool are injected (``conv``, ``pool``), as flax's examples inject
``conv``: the defaults are XLA's own; :mod:`vocal_jax.lowering` supplies the backend's
fastest (same parameters, same numbers). The module never names a mesh axis: data-parallel
batch-norm synchronisation is switched on by passing ``bn_axis_name`` from the training step
that owns the mesh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp

from vocal_jax import DOF_NAMES, paper
from vocal_jax.lowering import HeadStrategy, ModuleDef, Pool, xla_max_pool

NUM_HEADS = len(DOF_NAMES)
BN_EPSILON = 1e-5
Variables = dict[str, Any]
Part = Literal["all", "stem", "body"]
"""How much of a head one call runs: all of it, the stem alone (7×7 convolution, batch norm,
ReLU, max-pool), or the rest from the stem's output (:func:`apply_heads`' ``"fused_stem"``)."""
STEM_CONV, STEM_NORM = "conv_init", "bn_init"
STEM_LAYERS = (STEM_CONV, STEM_NORM)
"""The stem's layers (in :class:`ResNet`): its 7×7 convolution and its batch norm."""


class BasicBlock(nn.Module):
    """ResNet basic block: two 3×3 convolutions with a projection shortcut when shapes change."""

    filters: int
    conv: ModuleDef
    norm: ModuleDef
    strides: tuple[int, int] = (1, 1)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        residual = x
        y = self.conv(self.filters, (3, 3), self.strides)(x)
        y = nn.relu(self.norm()(y))
        y = self.conv(self.filters, (3, 3))(y)
        # Zero-initialised last scale: each block starts as the identity (Goyal et al., 2017).
        y = self.norm(scale_init=nn.initializers.zeros_init())(y)
        if residual.shape != y.shape:
            residual = self.conv(self.filters, (1, 1), self.strides, name="conv_proj")(residual)
            residual = self.norm(name="norm_proj")(residual)
        return nn.relu(residual + y)


class ResNet(nn.Module):
    """ResNet encoder on flow: 7×7/2 stem, 3×3/2 max-pool, stages of basic blocks, global pool.

    Attributes:
      stage_sizes: blocks per stage ([2, 2, 2, 2] for ResNet-18).
      width: channels of the first stage (64 in the paper); stage k has width·2^k.
      dtype: computation dtype (parameters stay float32).
      conv: the convolution module (``nn.Conv`` or a lowering's).
      norm: the batch-norm module, its mode and momentum set (:class:`VocalHead` builds it).
      pool: the "SAME" max pool ``(x, window, strides) → y``.
    """

    stage_sizes: Sequence[int]
    width: int
    dtype: Any
    conv: ModuleDef
    norm: ModuleDef
    pool: Pool

    @nn.compact
    def __call__(self, x: jax.Array, *, part: Part = "all") -> jax.Array:
        """(B, S, S, 2) flow → (B, width · 2^(stages − 1)) features; ``part="stem"``: → the
        stem's (B, ⌈S/4⌉, ⌈S/4⌉, width), which ``part="body"`` takes in their place."""
        conv = partial(self.conv, use_bias=False, dtype=self.dtype, padding="SAME")
        if part != "body":
            x = conv(self.width, (7, 7), (2, 2), padding=[(3, 3), (3, 3)], name=STEM_CONV)(x.astype(self.dtype))
            x = nn.relu(self.norm(name=STEM_NORM)(x))
            x = self.pool(x, (3, 3), (2, 2))
            if part == "stem":
                return x
        for i, blocks in enumerate(self.stage_sizes):
            for j in range(blocks):
                strides = (2, 2) if i > 0 and j == 0 else (1, 1)
                x = BasicBlock(self.width * 2**i, conv=conv, norm=self.norm, strides=strides)(x)
        return jnp.mean(x, axis=(1, 2))


class Decoder(nn.Module):
    """The MLP decoder: hidden ReLU layers (256, 128 by default), then one output."""

    hidden: Sequence[int] = paper.DECODER
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f: jax.Array) -> jax.Array:
        for units in self.hidden:
            f = nn.relu(nn.Dense(units, dtype=self.dtype)(f))
        return nn.Dense(1, dtype=self.dtype)(f)[..., 0]


class VocalHead(nn.Module):
    """One degree of freedom: encoder features and the decoder's prediction.

    Attributes:
      width: channels of the encoder's first stage (64 in the paper).
      stage_sizes: encoder blocks per stage (ResNet-18: [2, 2, 2, 2]; fewer stages, e.g.
        (1, 1), make a shallow model that compiles in a fraction of the time, for tests).
      decoder: the decoder's hidden layers.
      dtype: computation dtype (bfloat16: mixed precision, parameters stay float32).
      bn_momentum: batch-norm running-average momentum.
      bn_axis_name: mesh axis to average batch statistics over in training (None: the local
        batch only); set by the training step that owns the mesh.
      conv: the convolution module (default ``nn.Conv``; :mod:`vocal_jax.lowering` has others).
      pool: the "SAME" max pool (default XLA's).

    Returns:
      ``(features (B, width · 2^(stages − 1)) float32, prediction (B,) float32)``: 8·width for ResNet-18.

    A shallow head of two one-block stages (the default is ResNet-18's four of two):

    >>> head = VocalHead(width=4, stage_sizes=(1, 1), decoder=(8,))
    >>> v = head.init(jax.random.key(0), jnp.zeros((2, 32, 32, 2)), train=False)
    >>> [a.shape for a in head.apply(v, jnp.zeros((2, 32, 32, 2)), train=False)]
    [(2, 8), (2,)]
    """

    width: int = paper.WIDTH
    stage_sizes: Sequence[int] = paper.STAGE_SIZES
    decoder: Sequence[int] = paper.DECODER
    dtype: Any = jnp.float32
    bn_momentum: float = 0.9
    bn_axis_name: str | None = None
    conv: ModuleDef = nn.Conv
    pool: Pool = xla_max_pool

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool, part: Part = "all") -> Any:
        """``(features, prediction)``; with ``part="stem"`` the encoder's stem output alone, and
        with ``part="body"`` ``x`` is that output (:data:`Part`)."""
        norm = partial(
            nn.BatchNorm,
            use_running_average=not train,
            momentum=self.bn_momentum,
            epsilon=BN_EPSILON,
            dtype=self.dtype,
            axis_name=self.bn_axis_name if train else None,
        )
        encoder = ResNet(self.stage_sizes, self.width, self.dtype, conv=self.conv, norm=norm, pool=self.pool, name="encoder")
        if part == "stem":
            return encoder(x, part="stem")
        f = encoder(x, part=part)
        pred = Decoder(self.decoder, self.dtype, name="decoder")(f)
        return f.astype(jnp.float32), pred.astype(jnp.float32)


def init_heads(model: VocalHead, key: jax.Array, input_size: int | tuple[int, int], *, heads: int = NUM_HEADS) -> Variables:
    """Independently initialised variables of ``heads`` copies, stacked on a leading axis.

    Args:
      model: one head.
      key: a PRNG key, split into one per head.
      input_size: side of the square flow window, or its (rows, columns)
        (:attr:`vocal_jax.flow.FlowWindow.shape`).
      heads: how many copies.

    Returns:
      ``{"params": …, "batch_stats": …}``, every leaf of shape (heads, …).
    """
    rows, cols = (input_size, input_size) if isinstance(input_size, int) else input_size
    x = jnp.zeros((1, rows, cols, 2), jnp.float32)
    return jax.vmap(lambda k: model.init(k, x, train=False))(jax.random.split(key, heads))


def apply_heads(
    model: VocalHead, variables: Variables, x: jax.Array, *, train: bool, strategy: HeadStrategy
) -> tuple[jax.Array, jax.Array, Any]:
    """Run all heads on the same input batch, over the stacked variables.

    Args:
      model: the head module.
      variables: stacked ``{"params", "batch_stats"}`` with leading axis H.
      x: (B, S, S, 2) flow.
      train: batch statistics from the batch (and updated) vs running averages.
      strategy: ``"vmap"`` (one batched program over the head axis), ``"unroll"`` (H
        applications in the same traced graph) or ``"fused_stem"`` (``"unroll"``, but the H
        stems, which all read ``x``, run as one stem H× as wide: one convolution with H× the
        output channels instead of H narrow ones). All give the same numbers; the backend's
        choice is :attr:`vocal_jax.lowering.Kernels.strategy`.

    Returns:
      ``(features (H, B, D), predictions (H, B), new_batch_stats or None)``.
    """

    def one(m: VocalHead, v: Variables, inputs: jax.Array, part: Part = "all") -> tuple[Any, Any]:
        if train:
            out, updates = m.apply(v, inputs, train=True, part=part, mutable=["batch_stats"])
            return out, updates["batch_stats"]
        return m.apply(v, inputs, train=False, part=part), None

    if strategy == "vmap":
        (f, p), stats = jax.vmap(lambda v: one(model, v, x))(variables)
        return f, p, stats
    if strategy not in get_args(HeadStrategy):
        raise ValueError(f"strategy must be one of {', '.join(get_args(HeadStrategy))}; got {strategy!r}")
    heads = jax.tree_util.tree_leaves(variables)[0].shape[0]
    take: Callable[[int], Variables] = lambda h: jax.tree.map(lambda a: a[h], variables)
    stack: Callable[..., Any] = lambda *xs: jnp.stack(xs)
    if strategy == "unroll":
        outs = [one(model, take(h), x) for h in range(heads)]
    else:
        # One stem H× as wide: per channel the same convolution, batch norm and pool as each
        # head's own; the heads' channels side by side, head h's at [h·width, (h + 1)·width).
        stem = {k: {"encoder": {n: v["encoder"][n] for n in STEM_LAYERS if n in v["encoder"]}} for k, v in variables.items()}
        wide, stem_stats = one(model.clone(width=heads * model.width), jax.tree.map(_side_by_side, stem), x, "stem")
        outs = [one(model, take(h), wide[..., h * model.width : (h + 1) * model.width], "body") for h in range(heads)]
    stats = jax.tree.map(stack, *(o[1] for o in outs)) if train else None
    if train and strategy == "fused_stem":
        # Each part returns the whole collection: the stem's batch norm is updated by the stem only.
        stem_stats = jax.tree.map(partial(_stacked, heads=heads), stem_stats)
        stats = {**stats, "encoder": {**stats["encoder"], **stem_stats["encoder"]}}
    return stack(*(o[0][0] for o in outs)), stack(*(o[0][1] for o in outs)), stats


def _side_by_side(a: jax.Array) -> jax.Array:
    """(H, …, C) → (…, H · C): the heads' channels side by side (head-major)."""
    return jnp.moveaxis(a, 0, -2).reshape(*a.shape[1:-1], a.shape[0] * a.shape[-1])


def _stacked(a: jax.Array, *, heads: int) -> jax.Array:
    """The inverse of :func:`_side_by_side`: (…, H · C) → (H, …, C)."""
    return jnp.moveaxis(a.reshape(*a.shape[:-1], heads, a.shape[-1] // heads), -2, 0)


def head_param_count(params: Any, *, part: str | None = None) -> int:
    """Parameters of ONE head (leading stacked axis excluded); ``part``: "encoder" / "decoder"."""
    tree = params[part] if part else params
    return sum(leaf.size // leaf.shape[0] for leaf in jax.tree_util.tree_leaves(tree))
