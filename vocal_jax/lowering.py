"""Backend kernels: how the model is lowered on each backend, chosen in one place.

The model's mathematics does not depend on the backend; its speed does. Everything that is
there only for speed on one backend lives here, behind one door (:func:`for_backend`), and
reaches the model as plain injected pieces: a convolution module and a max-pool function for
:class:`vocal_jax.models.ResNet`, a head strategy for :func:`vocal_jax.models.apply_heads`,
and XLA compiler options for the programs that run it. Every choice gives the same
parameters and the same numbers (``tests/test_lowering.py``).

``"xla"`` (accelerators) hands every convolution and the max-pool gradient to XLA as they are
and vmaps the six heads (grouped convolutions, which XLA's GPU backend runs well).
``"cpu"`` avoids four slow spots of XLA:CPU in ResNet-18 (benchmarks/RESULTS.md, "train_step"):

(a) an image smaller than the window (the 2×2 last stage at 64×64 input): the algebraic
    simplifier swaps the operands (the image becomes the filter) and the result runs at
    ~2 GFLOP/s, against ~90 for the other convolutions; in the 64×64 step this alone was 85%
    of a head's forward+backward;
(b) the input gradient of a strided convolution into a small output (a 3×3 window over a
    zero-dilated 3×3 image), 7 GFLOP/s;
(c) the max-pool gradient, ``select_and_scatter``, which XLA:CPU expands into reductions that
    track indices in four int32 iotas, ~5× slower than :func:`max_pool`'s;
(d) vmapped (grouped) convolutions: a vmapped fwd+bwd of six width-16 heads took 8.1 s
    against 0.12 s for one head (``lax.map`` 15 s); the six applications unrolled in one graph,
    over the same stacked parameters, took 1.05 s;
(e) narrow convolutions: each head's 7×7 stem has 2 input channels and ``width`` outputs
    (8 in the default), which XLA:CPU runs at ~16 GFLOP/s; the six stems read the same flow,
    so one stem six times as wide computes the same channels in one convolution (six stems'
    forward and weight gradient at the default size: 58 ms against 20; the default's step
    266 ms against 206: benchmarks/RESULTS.md, "First run");
(f) the max-pool's forward as one 3×3 window: over the six stems' wide output at the paper's
    size it runs at a third of the speed of a 1×3 window followed by a 3×1 one.

(a) and (b) become a product of the patch matrix and the kernel (:func:`patches_conv`), (c)
compares strided taps with the output and (f) pools columns, then rows (:func:`max_pool`), (d)
unrolls the heads and (e) fuses their stems (``"fused_stem"``); and the convolutions run on
XLA:CPU's own Eigen kernels rather than YNNPACK (:data:`CPU_YNN_FUSIONS`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

LoweringName = Literal["xla", "cpu"]
HeadStrategy = Literal["vmap", "unroll", "fused_stem"]
ModuleDef = Callable[..., nn.Module]
Pool = Callable[[jax.Array, tuple[int, int], tuple[int, int]], jax.Array]

# YNNPACK for dots and reductions only: XLA:CPU's own (Eigen) convolutions beat YNNPACK's on
# every ResNet-18 layer here, 1.1–1.9× fwd+bwd at 224² (benchmarks/RESULTS.md, "train_step").
CPU_YNN_FUSIONS = "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"


def _needs_patches(x_shape: tuple[int, ...], kernel_shape: tuple[int, ...], strides: Sequence[int]) -> bool:
    """True where XLA:CPU's convolution is slow: an output no larger than the window.

    That covers cases (a) and (b) of the module docstring in ResNet-18: the last stage at
    64×64 input (a 2×2 image under a 3×3 window) and the strided convolution into it (its
    input gradient is a 3×3 window over a zero-dilated 3×3 image). Larger outputs stay on
    XLA's convolution, which beats the patch matrix there (the 7×7 stem at 224×224 by 3×).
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


def cpu_conv_general_dilated(
    lhs: jax.Array, rhs: jax.Array, window_strides: Sequence[int], padding: Any, *,
    lhs_dilation: Sequence[int] | None = None, rhs_dilation: Sequence[int] | None = None,
    dimension_numbers: Any = None, feature_group_count: int = 1, precision: Any = None, **kwargs: Any,
) -> jax.Array:
    """A drop-in for ``lax.conv_general_dilated`` in ``nn.Conv`` (its ``conv_general_dilated``)
    on XLA:CPU: :func:`patches_conv` for the undilated, ungrouped 2-D convolutions that XLA:CPU
    runs slowly (cases (a), (b)), XLA's convolution for the rest."""
    plain = (
        lhs.ndim == 4 and feature_group_count == 1 and not kwargs
        and all(d == 1 for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
        and _is_nhwc_hwio(dimension_numbers, lhs.ndim)
    )
    if plain and _needs_patches(lhs.shape, rhs.shape, window_strides):
        return patches_conv(lhs, rhs, window_strides, padding, precision=precision)
    return lax.conv_general_dilated(
        lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
        dimension_numbers=dimension_numbers, feature_group_count=feature_group_count, precision=precision, **kwargs,
    )


def _is_nhwc_hwio(dimension_numbers: Any, ndim: int) -> bool:
    """Flax's layout: channels last in the images, (spatial…, in, out) in the kernel."""
    expected = lax.conv_dimension_numbers((1,) * ndim, (1,) * ndim, ("NHWC", "HWIO", "NHWC"))
    return lax.conv_dimension_numbers((1,) * ndim, (1,) * ndim, dimension_numbers) == expected


def xla_max_pool(x: jax.Array, window: tuple[int, int], strides: tuple[int, int]) -> jax.Array:
    """"SAME"-padded 2-D max pool of (N, H, W, C), forward and gradient XLA's own."""
    return nn.max_pool(x, tuple(window), strides=tuple(strides), padding="SAME")


def max_pool(x: jax.Array, window: tuple[int, int], strides: tuple[int, int]) -> jax.Array:
    """"SAME"-padded 2-D max pool of (N, H, W, C), with a gradient built from strided taps.

    The forward is XLA's ``reduce_window`` over the columns, then over the rows (the same
    maxima, case (f)); the gradient is XLA's (each window's upstream gradient goes to its first
    maximum, in row-major window order), but computed by comparing the kh·kw strided taps with
    the output and scattering with strided pads (case (c)).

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
    # Columns, then rows: the same maxima (max is exact in any order) from two 1-D windows,
    # 3 + 3 comparisons instead of 9; the stem's pool of the paper's six heads (16 × 112² ×
    # 384 floats) takes 38–40 ms against 110–135 as one 3×3 window (case (f)).
    (top, bottom), (left, right) = lax.padtype_to_pads(x.shape[1:3], window, strides, "SAME")
    low = jnp.array(-jnp.inf, x.dtype)
    x = lax.reduce_window(x, low, lax.max, (1, 1, window[1], 1), (1, 1, strides[1], 1), [(0, 0), (0, 0), (left, right), (0, 0)])
    return lax.reduce_window(x, low, lax.max, (1, window[0], 1, 1), (1, strides[0], 1, 1), [(0, 0), (top, bottom), (0, 0), (0, 0)])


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


@dataclasses.dataclass(frozen=True, eq=False)
class Kernels:
    """Everything backend-specific about running the model.

    Attributes:
      name: "xla" or "cpu".
      conv: the convolution module the ResNet builds its layers from (``nn.Conv``-like).
      pool: the "SAME" max pool ``(x, window, strides) → y``.
      strategy: how :func:`vocal_jax.models.apply_heads` runs the stacked heads.
      compiler_options: XLA options for the programs that run the model (``jax.jit(...,
        compiler_options=…)``), or None.
      init_compiler_options: XLA options for the initialiser, which runs once (None: the
        defaults).
    """

    name: LoweringName
    conv: ModuleDef
    pool: Pool
    strategy: HeadStrategy
    compiler_options: dict[str, str] | None
    init_compiler_options: dict[str, str] | None = None


XLA = Kernels("xla", conv=nn.Conv, pool=xla_max_pool, strategy="vmap", compiler_options=None)
# LLVM at -O0 for the initialiser: it runs once, and on the CPU its threefry draws for every
# parameter of six heads take ~20 s to compile at the default level against ~3 s at -O0
# (the default model, 2-core AMD EPYC; benchmarks/RESULTS.md, "Tests").
CPU = Kernels(
    "cpu",
    conv=partial(nn.Conv, conv_general_dilated=cpu_conv_general_dilated),
    pool=max_pool,
    strategy="fused_stem",
    compiler_options={"xla_cpu_experimental_ynn_fusion_type": CPU_YNN_FUSIONS},
    init_compiler_options={"xla_backend_optimization_level": "0"},
)


def for_backend(backend: str | None = None) -> Kernels:
    """The kernels for ``backend`` (default: JAX's default backend): :data:`CPU` on "cpu", else :data:`XLA`."""
    return CPU if (backend or jax.default_backend()) == "cpu" else XLA
