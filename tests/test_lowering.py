"""The backend kernels: the CPU lowering gives the same parameters and numbers as XLA's own."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from vocal_jax import lowering, models

DN = ("NHWC", "HWIO", "NHWC")


@pytest.mark.parametrize(
    "shape, kernel, strides, padding",
    [
        ((2, 2, 2, 8), (3, 3, 8, 4), (1, 1), "SAME"),  # the 2×2 last stage at 64×64 input
        ((2, 3, 3, 8), (3, 3, 8, 4), (2, 2), "SAME"),  # strided into a 2×2 output
        ((2, 9, 7, 3), (7, 7, 3, 5), (2, 2), [(3, 3), (3, 3)]),  # the stem's explicit padding
        ((2, 4, 4, 6), (1, 1, 6, 4), (2, 2), "SAME"),  # 1×1 projection
    ],
)
def test_patches_conv_equals_xla_convolution_and_its_gradients(shape, kernel, strides, padding):
    x = jax.random.normal(jax.random.key(0), shape)
    w = jax.random.normal(jax.random.key(1), kernel)
    ref = lambda x, w: lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=DN)
    ours = lambda x, w: lowering.patches_conv(x, w, strides, padding)
    np.testing.assert_allclose(ours(x, w), ref(x, w), rtol=1e-5, atol=1e-5)
    loss = lambda f: lambda x, w: jnp.sum(jnp.sin(f(x, w)))
    for g_ours, g_ref in zip(jax.grad(loss(ours), (0, 1))(x, w), jax.grad(loss(ref), (0, 1))(x, w)):
        np.testing.assert_allclose(g_ours, g_ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "shape, window, strides",
    [((2, 9, 8, 3), (3, 3), (2, 2)), ((1, 8, 9, 2), (3, 3), (2, 2)), ((1, 7, 6, 1), (2, 3), (2, 1)), ((1, 5, 5, 2), (3, 3), (1, 1))],
)
def test_max_pool_equals_flax_max_pool_with_ties_in_the_gradient(shape, window, strides):
    # Integers: many equal maxima in a window, so the tie rule of the gradient is exercised;
    # odd and even sides, so "SAME" pads at the end only or at both ends.
    x = jnp.floor(jax.random.uniform(jax.random.key(0), shape) * 4)
    ref = lambda x: nn.max_pool(x, window, strides=strides, padding="SAME")
    ours = lambda x: lowering.max_pool(x, window, strides)
    np.testing.assert_array_equal(lowering.xla_max_pool(x, window, strides), ref(x))
    np.testing.assert_array_equal(ours(x), ref(x))
    np.testing.assert_array_equal(jax.jit(ours)(-x), ref(-x))
    g = jax.random.normal(jax.random.key(1), ref(x).shape)
    # Overlapping windows add their gradients in another order: equal up to float rounding; a
    # gradient routed to another of the tied maxima would differ by O(1).
    np.testing.assert_allclose(jax.vjp(ours, x)[1](g)[0], jax.vjp(ref, x)[1](g)[0], rtol=1e-6, atol=1e-6)


def test_cpu_lowering_and_compiler_options_keep_the_numbers():
    """A 64×64 input puts the last stage at 2×2 (the patch-matrix path) and runs the max-pool."""
    cpu = models.VocalHead(width=4, decoder=(8, 4), conv=lowering.CPU.conv, pool=lowering.CPU.pool)
    xla = models.VocalHead(width=4, decoder=(8, 4), conv=lowering.XLA.conv, pool=lowering.XLA.pool)
    init = jax.jit(lambda k: cpu.init(k, jnp.zeros((1, 64, 64, 2)), train=False), compiler_options=lowering.CPU.init_compiler_options)
    variables = init(jax.random.key(0))
    assert jax.tree.structure(variables) == jax.tree.structure(jax.eval_shape(lambda k: xla.init(k, jnp.zeros((1, 64, 64, 2)), train=False), jax.random.key(0)))
    x = jax.random.normal(jax.random.key(1), (4, 64, 64, 2))

    def loss(model):
        def f(params):
            (feat, pred), _ = model.apply({**variables, "params": params}, x, train=True, mutable=["batch_stats"])
            return jnp.sum(feat**2) + jnp.sum(pred)
        return f

    assert lowering.CPU.compiler_options == {"xla_cpu_experimental_ynn_fusion_type": lowering.CPU_YNN_FUSIONS}
    assert lowering.XLA.compiler_options is None and lowering.XLA.init_compiler_options is None
    assert lowering.for_backend("cpu") is lowering.CPU and lowering.for_backend("gpu") is lowering.XLA
    ours = jax.jit(jax.value_and_grad(loss(cpu)), compiler_options=lowering.CPU.compiler_options)(variables["params"])
    ref = jax.jit(jax.value_and_grad(loss(xla)))(variables["params"])
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-4)
