"""The stacked six-head model (vocal_jax.models): parameter count, independent heads, vmap = unroll = fused stem, batch-norm momentum."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vocal_jax import config as config_lib
from vocal_jax import lowering, models, state

KERNELS = lowering.for_backend()
# Two one-block stages: independence and vmap = unroll hold at any depth, and eager ResNet-18
# heads cost ~3× the time (the parameter count above keeps ResNet-18's structure).
TINY = models.VocalHead(width=8, stage_sizes=(1, 1), decoder=(32, 16), conv=KERNELS.conv, pool=KERNELS.pool)


def _init(model: models.VocalHead, seed: int) -> models.Variables:
    """init_heads compiled as training compiles it (eagerly, each vmapped draw compiles alone)."""
    return jax.jit(lambda k: models.init_heads(model, k, 32), compiler_options=KERNELS.init_compiler_options)(jax.random.key(seed))


def test_encoder_parameter_count_at_paper_width():
    variables = jax.eval_shape(lambda k: models.init_heads(models.VocalHead(width=64), k, 224), jax.random.key(0))
    # Independent count: convolutions (no bias) + batch norm (scale, bias) of ResNet-18 on 2 channels.
    conv = lambda k, cin, cout: k * k * cin * cout + 2 * cout
    expected = conv(7, 2, 64)
    for i, (cin, cout) in enumerate([(64, 64), (64, 128), (128, 256), (256, 512)]):
        expected += conv(3, cin, cout) + conv(3, cout, cout) + 2 * conv(3, cout, cout)
        if i > 0:
            expected += conv(1, cin, cout)
    assert models.head_param_count(variables["params"], part="encoder") == expected == 11_173_376
    assert models.head_param_count(variables["params"], part="decoder") == 512 * 256 + 256 + 256 * 128 + 128 + 128 + 1
    for leaf in jax.tree_util.tree_leaves(variables):
        assert leaf.shape[0] == models.NUM_HEADS


def test_heads_are_independent_and_vmapped():
    variables = _init(TINY, 1)
    x = jax.random.normal(jax.random.key(2), (5, 32, 32, 2))
    f, p, _ = models.apply_heads(TINY, variables, x, train=False, strategy=KERNELS.strategy)
    assert f.shape == (6, 5, 16) and p.shape == (6, 5)  # width · 2 features after two stages
    assert bool(jnp.all(f >= 0)), "features follow a ReLU and the pool"
    for h in (0, 4):
        one = jax.tree.map(lambda a: a[h], variables)
        fh, ph = TINY.apply(one, x, train=False)
        np.testing.assert_allclose(f[h], fh, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(p[h], ph, rtol=1e-5, atol=1e-6)
    assert not np.allclose(p[0], p[1])
    # The three ways of running the stacked heads agree, in training mode too (statistics included).
    a = models.apply_heads(TINY, variables, x, train=True, strategy="vmap")
    for strategy in ("unroll", "fused_stem"):
        b = models.apply_heads(TINY, variables, x, train=True, strategy=strategy)
        assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
        for u, w in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_allclose(u, w, rtol=1e-4, atol=1e-4)



def test_bn_momentum_sets_the_running_average():
    """One training-mode apply from the initial statistics (mean 0, var 1): the running mean
    becomes (1 − m) · the batch mean, so momenta 0.9 and 0.5 give means in the ratio 1 : 5.
    (The heads test's model, variables and input shape: its eager kernels are compiled already.)"""
    x = jax.random.normal(jax.random.key(2), (5, 32, 32, 2)) + 1.0
    stats = {}
    for m in (0.9, 0.5):
        model = TINY.clone(bn_momentum=m)
        variables = _init(model, 1)
        _, _, new = models.apply_heads(model, variables, x, train=True, strategy="unroll")
        stats[m] = jax.device_get(new["encoder"]["bn_init"])
    assert stats[0.9]["mean"].shape == (6, 8)
    assert not np.allclose(stats[0.9]["mean"], stats[0.5]["mean"])
    np.testing.assert_allclose(stats[0.5]["mean"], 5.0 * stats[0.9]["mean"], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(stats[0.5]["var"] - 0.5, 5.0 * (stats[0.9]["var"] - 0.9), rtol=1e-4, atol=1e-6)


def test_build_model_passes_bn_momentum_through():
    cfg = config_lib.load_config("synthetic:runlocal")
    config_lib.apply_overrides(cfg, ["model.bn_momentum=0.5"])
    model, _, _ = state.build_model(cfg, KERNELS)
    assert model.bn_momentum == 0.5
    assert state.build_model(config_lib.load_config("synthetic:runlocal"), KERNELS)[0].bn_momentum == 0.9


def test_build_model_passes_the_stage_sizes_through():
    cfg = config_lib.load_config("synthetic:runlocal")
    assert tuple(state.build_model(cfg, KERNELS)[0].stage_sizes) == (2, 2, 2, 2)
    config_lib.apply_overrides(cfg, ["model.stage_sizes=(1, 1)"])
    assert tuple(state.build_model(cfg, KERNELS)[0].stage_sizes) == (1, 1)
