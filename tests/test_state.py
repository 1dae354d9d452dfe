"""The train state and optimizer (vocal_jax.state): per-head clipping, the schedule, the weight-decay mask, abstract shapes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import tiny_config
from vocal_jax import lowering, models, state
from vocal_jax.parallel import make_mesh


def test_clip_by_head_norm_clips_each_head_separately():
    rng = np.random.default_rng(0)
    grads = {"a": rng.normal(size=(6, 3)).astype(np.float32), "b": {"c": rng.normal(size=(6, 2, 2)).astype(np.float32)}}
    scale = np.array([10.0, 0.1, 3.0, 0.5, 1.0, 7.0], np.float32)  # heads 0, 2, 5 above norm 2; 1, 3, 4 below
    norms = np.sqrt((grads["a"] ** 2).sum(1) + (grads["b"]["c"] ** 2).sum((1, 2)))
    grads = jax.tree.map(lambda g: g * (scale / norms).reshape((-1,) + (1,) * (g.ndim - 1)), grads)
    tx = state.clip_by_head_norm(2.0)
    out, _ = tx.update(grads, tx.init(grads))
    np.testing.assert_allclose(state.head_norms(out), np.minimum(scale, 2.0), rtol=1e-6)
    for leaf_in, leaf_out in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(out)):
        for h in (1, 3, 4):  # below the norm: untouched
            np.testing.assert_array_equal(leaf_out[h], leaf_in[h])
        for h in (0, 2, 5):  # above: the same direction, scaled
            np.testing.assert_allclose(leaf_out[h], leaf_in[h] * 2.0 / scale[h], rtol=1e-6)


def test_schedule_warm_up_and_final_fraction():
    s = state.make_schedule(learning_rate=1e-2, warmup_steps=10, total_steps=100)
    assert float(s(0)) == 0.0
    assert float(s(5)) == pytest.approx(5e-3, rel=1e-6)
    assert float(s(10)) == pytest.approx(1e-2, rel=1e-6)
    end = 1e-2 * 0.01  # FINAL_LR_FRACTION of the peak, written out
    assert state.FINAL_LR_FRACTION == 0.01
    assert float(s(55)) == pytest.approx(end + (1e-2 - end) * 0.5, rel=1e-5)  # half-way down the cosine
    assert float(s(100)) == pytest.approx(end, rel=1e-5)
    short = state.make_schedule(learning_rate=1.0, warmup_steps=10, total_steps=5)  # warm-up clamped inside the run
    assert float(short(4)) == pytest.approx(1.0) and float(short(5)) == pytest.approx(0.01, rel=1e-5)


def test_weight_decay_skips_biases_and_norm_scales():
    """One AdamW update with a zero gradient moves a parameter by −lr·wd·p, only where it is
    decayed (with the per-head clipping in front, as the configs train)."""
    shapes = jax.eval_shape(lambda k: models.init_heads(models.VocalHead(width=4, decoder=(8, 4)), k, 32), jax.random.key(0))["params"]
    params = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), shapes)
    tx = state.make_optimizer(lambda step: 0.1, weight_decay=0.5, grad_clip=1.0)
    updates, _ = jax.jit(tx.update)(jax.tree.map(jnp.zeros_like, params), tx.init(params), params)
    flat = jax.tree_util.tree_flatten_with_path(updates)[0]
    kinds = set()
    for path, u in flat:
        name = jax.tree_util.keystr(path[-1:])
        kinds.add(name)
        expected = -0.05 if "kernel" in name else 0.0  # convolution and dense kernels decay; bias, scale do not
        np.testing.assert_allclose(u, expected, rtol=1e-6, err_msg=jax.tree_util.keystr(path))
    assert kinds == {"['kernel']", "['bias']", "['scale']"}


def test_abstract_train_state_matches_the_created_one(tmp_path):
    # The loop tests' model and optimizer: their compiled initialiser is in the compilation cache.
    cfg = tiny_config(tmp_path, tmp_path / "cache", "train.steps=12")
    kernels = lowering.for_backend()
    model, _, tx = state.build_model(cfg, kernels)
    mesh = make_mesh()
    abstract = state.abstract_train_state(model, tx, input_size=32, mesh=mesh)
    created = state.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=32, mesh=mesh, compiler_options=kernels.init_compiler_options)
    assert jax.tree_util.tree_structure(abstract) == jax.tree_util.tree_structure(created)
    for a, c in zip(jax.tree_util.tree_leaves(abstract), jax.tree_util.tree_leaves(created)):
        assert isinstance(a, jax.ShapeDtypeStruct)
        assert (a.shape, a.dtype) == (c.shape, c.dtype)
        assert a.sharding == c.sharding
    assert int(created.step) == 0 and created.key.shape == (2,)
    assert all(leaf.shape[0] == models.NUM_HEADS for leaf in jax.tree_util.tree_leaves((created.params, created.batch_stats)))
