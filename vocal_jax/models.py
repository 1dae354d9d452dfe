"""The VOCAL model: six ResNet-18 encoder + MLP decoder heads, stacked on a leading axis.

One head (SPEC §4) maps 2-channel flow (B, S, S, 2) to a non-negative feature (B, 8·width)
(512 at the paper's width 64: it follows a ReLU and the global average pool) and one DoF
prediction (B,). The six heads are ONE model: every parameter and batch-norm statistic carries
a leading axis of 6 and the forward pass is ``jax.vmap`` over it, or the six applications
unrolled in one graph (:func:`apply_heads`).

Each backend gets the lowering it runs fastest (:func:`default_lowering`): XLA's own
convolutions and max-pool on accelerators; on CPU, a patch-matrix product for the
convolutions XLA:CPU runs slowly (:func:`patches_conv`) and a max-pool gradient from strided
taps (:func:`max_pool`). Same parameters, same numbers.

The module never names a mesh axis: data-parallel batch-norm synchronisation is switched on by
passing ``bn_axis_name`` from the training step that owns the mesh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from vocal_jax import DOF_NAMES

NUM_HEADS = len(DOF_NAMES)
Variables = dict[str, Any]
ModuleDef = Callable[..., nn.Module]
Lowering = Literal["xla", "cpu"]


def default_lowering() -> Lowering:
    """How to lower the convolutions and the max-pool here: "cpu" on CPU, "xla" elsewhere.

    "xla" hands every convolution and the max-pool gradient to XLA as they are. On XLA:CPU
    that is slow in three places of ResNet-18, all of which "cpu" avoids (same parameters,
    same numbers; measured in benchmarks/RESULTS.md, "train_step"):

    (a) an image smaller than the window (the 2×2 last stage at 64×64 input): the algebraic
        simplifier swaps the operands (the image becomes the filter) and the result runs at
        ~2 GFLOP/s, against ~90 for convolutions YNNPACK takes; in the 64×64 step this alone
        was 85% of a head's forward+backward;
    (b) the input gradient of a strided convolution into a small output (a 3×3 window over a
        zero-dilated 3×3 image), 7 GFLOP/s;
    (c) the max-pool gradient, ``select_and_scatter``, which XLA:CPU expands into reductions
        that track indices in four int32 iotas, ~5× slower than :func:`max_pool`'s.

    (a) and (b) become a product of the patch matrix and the kernel (:func:`patches_conv`);
    (c) compares strided taps with the output (:func:`max_pool`).
    """
    return "cpu" if jax.default_backend() == "cpu" else "xla"


# YNNPACK for dots and reductions only: XLA:CPU's own (Eigen) convolutions beat YNNPACK's on
# every ResNet-18 layer here, 1.1–1.9× fwd+bwd at 224² (benchmarks/RESULTS.md, "train_step").
CPU_YNN_FUSIONS = "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"


def compiler_options(lowering: Lowering | None = None) -> dict[str, str] | None:
    """XLA options for the programs that run the model (``jax.jit(..., compiler_options=…)``).

    With the "cpu" lowering, convolutions stay with XLA:CPU's Eigen kernels instead of YNNPACK
    (``xla_cpu_experimental_ynn_fusion_type`` without convolutions); the six-head step at
    224² then takes ~0.8× the time. None elsewhere.
    """
    return {"xla_cpu_experimental_ynn_fusion_type": CPU_YNN_FUSIONS} if (lowering or default_lowering()) == "cpu" else None


def _needs_patches(x_shape: tuple[int, ...], kernel_shape: tuple[int, ...], strides: Sequence[int]) -> bool:
    """True where XLA:CPU's convolution is slow: an output no larger than the window.

    That covers cases (a) and (b) of :func:`default_lowering` in ResNet-18: the last stage
    at 64×64 input (a 2×2 image under a 3×3 window) and the strided convolution into it
    (its input gradient is a 3×3 window over a zero-dilated 3×3 image). Larger outputs stay
    on YNNPACK, which beats the patch matrix there (the 7×7 stem at 224×224 by 3×).
    """
    windows = kernel_shape[:-2]
    outputs = [-(-x // s) for x, s in zip(x_shape[1:-1], strides)]
    return any(o <= k for o, k in zip(outputs, windows) if k > 1) or any(x < k for x, k in zip(x_shape[1:-1], windows))


def patches_conv(
    x: jax.Array, kernel: jax.Array, strides: Sequence[int], padding: str | Sequence[tuple[int, int]], *, precision: Any = None
) -> jax.Array:
    """A 2-D NHWC × HWIO convolution as one product of the patch matrix and the kernel.

    Args:
      x: (N, H, W, C) images.
      kernel: (kh, kw, C, O).
      strides: (sh, sw).
      padding: "SAME", "VALID" or explicit ((top, bottom), (left, right)).
      precision: passed to the product.

    Returns:
      (N, Ho, Wo, O), equal to ``lax.conv_general_dilated`` with the same arguments.

    >>> x, k = jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 5))
    >>> y = patches_conv(x, k, (2, 2), "SAME")
    >>> y.shape, bool(jnp.allclose(y, lax.conv_general_dilated(x, k, (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))))
    ((1, 2, 2, 5), True)
    """
    kh, kw, cin, cout = kernel.shape
    n, h, w, _ = x.shape
    sh, sw = strides
    pads = lax.padtype_to_pads((h, w), (kh, kw), (sh, sw), padding) if isinstance(padding, str) else [tuple(p) for p in padding]
    x = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    ho, wo = (x.shape[1] - kh) // sh + 1, (x.shape[2] - kw) // sw + 1
    # Tap-major, channel-minor: the row order of kernel.reshape(kh · kw · C, O).
    taps = [
        lax.slice(x, (0, i, j, 0), (n, i + (ho - 1) * sh + 1, j + (wo - 1) * sw + 1, cin), (1, sh, sw, 1))
        for i in range(kh)
        for j in range(kw)
    ]
    patches = taps[0] if len(taps) == 1 else jnp.concatenate(taps, axis=-1)
    return lax.dot_general(patches, kernel.reshape(kh * kw * cin, cout), (((3,), (0,)), ((), ())), precision=precision)


def conv_general(lowering: Lowering) -> Callable[..., jax.Array]:
    """A drop-in for ``lax.conv_general_dilated`` in ``nn.Conv`` (its ``conv_general_dilated``).

    ``"xla"``: always XLA's convolution. ``"cpu"``: :func:`patches_conv` for the undilated,
    ungrouped 2-D convolutions that XLA:CPU runs slowly (:func:`default_lowering`), XLA's
    convolution for the rest.
    """
    _check_lowering(lowering)

    def conv(
        lhs: jax.Array, rhs: jax.Array, window_strides: Sequence[int], padding: Any, *,
        lhs_dilation: Sequence[int] | None = None, rhs_dilation: Sequence[int] | None = None,
        dimension_numbers: Any = None, feature_group_count: int = 1, precision: Any = None, **kwargs: Any,
    ) -> jax.Array:
        plain = (
            lowering == "cpu" and lhs.ndim == 4 and feature_group_count == 1 and not kwargs
            and all(d == 1 for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
            and _is_nhwc_hwio(dimension_numbers, lhs.ndim)
        )
        if plain and _needs_patches(lhs.shape, rhs.shape, window_strides):
            return patches_conv(lhs, rhs, window_strides, padding, precision=precision)
        return lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
            dimension_numbers=dimension_numbers, feature_group_count=feature_group_count, precision=precision, **kwargs,
        )

    return conv


def _check_lowering(lowering: str) -> None:
    if lowering not in ("xla", "cpu"):
        raise ValueError(f"lowering must be 'xla' or 'cpu'; got {lowering!r}")


def _is_nhwc_hwio(dimension_numbers: Any, ndim: int) -> bool:
    """Flax's layout: channels last in the images, (spatial…, in, out) in the kernel."""
    expected = lax.conv_dimension_numbers((1,) * ndim, (1,) * ndim, ("NHWC", "HWIO", "NHWC"))
    return lax.conv_dimension_numbers((1,) * ndim, (1,) * ndim, dimension_numbers) == expected


def max_pool(x: jax.Array, window: tuple[int, int], strides: tuple[int, int]) -> jax.Array:
    """"SAME"-padded 2-D max pool of (N, H, W, C), with a gradient built from strided taps.

    The forward is XLA's ``reduce_window``; the gradient is XLA's too (each window's upstream
    gradient goes to its first maximum, in row-major window order), but computed by
    comparing the kh·kw strided taps with the output and scattering with strided pads.
    ``nn.max_pool``'s own gradient (``select_and_scatter``) is expanded by XLA:CPU into
    index-tracking reductions over four int32 iotas, ~5× slower (:func:`default_lowering`).

    Args:
      x: (N, H, W, C).
      window: (kh, kw).
      strides: (sh, sw).

    Returns:
      (N, ⌈H/sh⌉, ⌈W/sw⌉, C).

    >>> x = jnp.arange(16.0).reshape(1, 4, 4, 1)  # "SAME" pads one row and column at the end
    >>> max_pool(x, (3, 3), (2, 2))[0, :, :, 0]
    Array([[10., 11.],
           [14., 15.]], dtype=float32)
    """
    return _max_pool(x, tuple(window), tuple(strides))


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _max_pool(x: jax.Array, window: tuple[int, int], strides: tuple[int, int]) -> jax.Array:
    pads = lax.padtype_to_pads(x.shape[1:3], window, strides, "SAME")
    return lax.reduce_window(x, jnp.array(-jnp.inf, x.dtype), lax.max, (1, *window, 1), (1, *strides, 1), [(0, 0), *pads, (0, 0)])


def _max_pool_fwd(x: jax.Array, window: tuple[int, int], strides: tuple[int, int]) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    y = _max_pool(x, window, strides)
    return y, (x, y)


def _max_pool_bwd(window: tuple[int, int], strides: tuple[int, int], residuals: tuple[jax.Array, jax.Array], g: jax.Array) -> tuple[jax.Array]:
    x, y = residuals
    pads = lax.padtype_to_pads(x.shape[1:3], window, strides, "SAME")
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)), constant_values=-jnp.inf)
    n, hp, wp, c = xp.shape
    (ho, wo), (sh, sw) = y.shape[1:3], strides
    zero = jnp.zeros((), g.dtype)
    taken = jnp.zeros(y.shape, bool)
    grad = jnp.zeros(xp.shape, g.dtype)
    for i in range(window[0]):
        for j in range(window[1]):
            tap = lax.slice(xp, (0, i, j, 0), (n, i + (ho - 1) * sh + 1, j + (wo - 1) * sw + 1, c), (1, sh, sw, 1))
            hit = (tap == y) & ~taken  # the first maximum of each window takes its gradient
            taken = taken | hit
            spread = [(0, 0, 0), (i, hp - i - (ho - 1) * sh - 1, sh - 1), (j, wp - j - (wo - 1) * sw - 1, sw - 1), (0, 0, 0)]
            grad = grad + lax.pad(jnp.where(hit, g, zero), zero, spread)
    return (grad[:, pads[0][0] : pads[0][0] + x.shape[1], pads[1][0] : pads[1][0] + x.shape[2]],)


_max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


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
      bn_momentum: batch-norm running-average momentum.
      bn_axis_name: mesh axis to average batch statistics over (None: local batch only).
      lowering: how convolutions and the max-pool are lowered (None: :func:`default_lowering`).
    """

    stage_sizes: Sequence[int]
    width: int = 64
    dtype: Any = jnp.float32
    bn_momentum: float = 0.9
    bn_axis_name: str | None = None
    lowering: Lowering | None = None

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        lowering = self.lowering or default_lowering()
        conv = partial(nn.Conv, use_bias=False, dtype=self.dtype, padding="SAME", conv_general_dilated=conv_general(lowering))
        norm = partial(
            nn.BatchNorm,
            use_running_average=not train,
            momentum=self.bn_momentum,
            epsilon=1e-5,
            dtype=self.dtype,
            axis_name=self.bn_axis_name if train else None,
        )
        x = conv(self.width, (7, 7), (2, 2), padding=[(3, 3), (3, 3)], name="conv_init")(x.astype(self.dtype))
        x = nn.relu(norm(name="bn_init")(x))
        if lowering == "cpu":
            x = max_pool(x, (3, 3), (2, 2))
        else:
            x = nn.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")
        for i, blocks in enumerate(self.stage_sizes):
            for j in range(blocks):
                strides = (2, 2) if i > 0 and j == 0 else (1, 1)
                x = BasicBlock(self.width * 2**i, conv=conv, norm=norm, strides=strides)(x)
        return jnp.mean(x, axis=(1, 2))


ResNet18 = partial(ResNet, stage_sizes=(2, 2, 2, 2))


class Decoder(nn.Module):
    """The MLP decoder: hidden ReLU layers (256, 128 by default), then one output."""

    hidden: Sequence[int] = (256, 128)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f: jax.Array) -> jax.Array:
        for units in self.hidden:
            f = nn.relu(nn.Dense(units, dtype=self.dtype)(f))
        return nn.Dense(1, dtype=self.dtype)(f)[..., 0]


class VocalHead(nn.Module):
    """One degree of freedom: encoder features and the decoder's prediction.

    ``dtype`` is the computation dtype (bfloat16: mixed precision, parameters stay float32);
    ``lowering`` as in :class:`ResNet`.

    Returns:
      ``(features (B, 8·width) float32, prediction (B,) float32)``.
    """

    width: int = 64
    stage_sizes: Sequence[int] = (2, 2, 2, 2)
    decoder: Sequence[int] = (256, 128)
    dtype: Any = jnp.float32
    bn_axis_name: str | None = None
    lowering: Lowering | None = None

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> tuple[jax.Array, jax.Array]:
        f = ResNet(
            self.stage_sizes, self.width, self.dtype, bn_axis_name=self.bn_axis_name, lowering=self.lowering, name="encoder"
        )(x, train=train)
        pred = Decoder(self.decoder, self.dtype, name="decoder")(f)
        return f.astype(jnp.float32), pred.astype(jnp.float32)


def init_heads(model: VocalHead, key: jax.Array, input_size: int, *, heads: int = NUM_HEADS) -> Variables:
    """Independently initialised variables of ``heads`` copies, stacked on a leading axis.

    Returns:
      ``{"params": …, "batch_stats": …}``, every leaf of shape (heads, …).
    """
    x = jnp.zeros((1, input_size, input_size, 2), jnp.float32)
    return jax.vmap(lambda k: model.init(k, x, train=False))(jax.random.split(key, heads))


HeadStrategy = Literal["vmap", "unroll"]


def default_strategy() -> HeadStrategy:
    """How to run the six heads on this backend.

    ``jax.vmap`` turns each convolution of the stacked heads into one grouped convolution
    (feature_group_count = 6). XLA's GPU backend runs those well; its CPU backend does not: on
    our 2-core CPU a vmapped fwd+bwd of six width-16 heads took 8.1 s against 0.12 s for one
    head, and ``lax.map`` over the heads 15 s. Unrolling the six applications inside the
    jitted step (one graph, the same stacked parameters) took 1.05 s. See benchmarks/RESULTS.md.
    """
    return "unroll" if jax.default_backend() == "cpu" else "vmap"


def apply_heads(
    model: VocalHead, variables: Variables, x: jax.Array, *, train: bool, strategy: HeadStrategy | None = None
) -> tuple[jax.Array, jax.Array, Any]:
    """Run all heads on the same input batch, over the stacked variables.

    Args:
      model: the head module.
      variables: stacked ``{"params", "batch_stats"}`` with leading axis H.
      x: (B, S, S, 2) flow.
      train: batch statistics from the batch (and updated) vs running averages.
      strategy: ``"vmap"`` (one batched program over the head axis) or ``"unroll"`` (H
        applications in the same traced graph); default :func:`default_strategy`. Both give
        the same numbers.

    Returns:
      ``(features (H, B, D), predictions (H, B), new_batch_stats or None)``.
    """

    def one(v: Variables) -> tuple[jax.Array, jax.Array, Any]:
        if train:
            (f, p), updates = model.apply(v, x, train=True, mutable=["batch_stats"])
            return f, p, updates["batch_stats"]
        f, p = model.apply(v, x, train=False)
        return f, p, None

    strategy = strategy or default_strategy()
    if strategy == "vmap":
        return jax.vmap(one)(variables)
    if strategy != "unroll":
        raise ValueError(f"strategy must be 'vmap' or 'unroll'; got {strategy!r}")
    heads = jax.tree_util.tree_leaves(variables)[0].shape[0]
    outs = [one(jax.tree.map(lambda a, h=h: a[h], variables)) for h in range(heads)]
    stack = lambda *xs: jnp.stack(xs)
    stats = jax.tree.map(stack, *(o[2] for o in outs)) if train else None
    return stack(*(o[0] for o in outs)), stack(*(o[1] for o in outs)), stats


def head_param_count(params: Any, *, part: str | None = None) -> int:
    """Parameters of ONE head (leading stacked axis excluded); ``part``: "encoder" / "decoder"."""
    tree = params[part] if part else params
    return sum(leaf.size // leaf.shape[0] for leaf in jax.tree_util.tree_leaves(tree))
