"""Prediction on all devices (vocal_jax.inference): the valid rows of padded batches, the noisy views, metric units."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from tests.conftest import tiny_config
from vocal_jax import inference, lowering, models, state
from vocal_jax.parallel import make_mesh

KERNELS = lowering.for_backend()
B = 8


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    # The training tests' tiny model (VocalHead(width=4, stage_sizes=(1, 1), decoder=(8, 4)), 32 px), initialised by
    # init_heads inside create_train_state, and their eval batch (8): the initialiser and the
    # predict program compiled for them serve this module through the compilation cache.
    base = tmp_path_factory.mktemp("inference")
    model, _, tx = state.build_model(tiny_config(base, base / "cache", "train.steps=12"), KERNELS)
    assert model == models.VocalHead(width=4, stage_sizes=(1, 1), decoder=(8, 4), conv=KERNELS.conv, pool=KERNELS.pool)
    mesh = make_mesh()
    ts = state.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=32, mesh=mesh, compiler_options=KERNELS.init_compiler_options)
    variables = {"params": ts.params, "batch_stats": ts.batch_stats}
    predict = inference.make_predict(mesh, model, kernels=KERNELS)
    rng = np.random.default_rng(0)
    flows = (rng.normal(size=(16, 32, 32, 2)) * 2).astype(np.float32)
    labels = rng.normal(size=(16, 6)).astype(np.float32)
    return mesh, variables, predict, flows, labels


def _batches(flows, labels, rows, valid_last):
    """Fixed-size batches of ``rows`` (a multiple of B); the last one has ``valid_last`` real rows."""
    out = []
    for k in range(0, len(rows), B):
        idx = rows[k : k + B]
        out.append(({"flow": flows[idx], "label": labels[idx]}, B if k + B < len(rows) else valid_last))
    return out


def test_predict_rows_keeps_exactly_the_valid_rows(setup):
    mesh, variables, predict, flows, labels = setup
    # Rows 0 … 11; the last batch's other 4 rows are padding (here: other flows, not repeats).
    rows = inference.predict_rows(predict, variables, mesh, _batches(flows, labels, np.arange(16), 4))
    assert {k: v.shape for k, v in rows.items()} == {"features": (6, 12, 8), "predictions": (6, 12), "labels": (12, 6)}
    assert rows["features"].dtype == rows["predictions"].dtype == np.float32
    np.testing.assert_array_equal(rows["labels"], labels[:12])
    # The same rows predicted in full batches arranged otherwise (rows 4 … 11, then 0 … 3 and 12 … 15).
    order = np.r_[4:12, 0:4, 12:16]
    ref = inference.predict_rows(predict, variables, mesh, _batches(flows, labels, order, B))
    back = np.argsort(order)[:12]
    np.testing.assert_allclose(rows["predictions"], ref["predictions"][:, back], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rows["features"], ref["features"][:, back], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(ref["labels"][back], labels[:12])
    assert bool(np.all(rows["features"] >= 0)) and not np.allclose(rows["predictions"][0], rows["predictions"][1])


def test_noisy_views_are_seeded(setup):
    mesh, variables, predict, flows, labels = setup
    batches = _batches(flows, labels, np.arange(16), 4)
    a = inference.predict_rows(predict, variables, mesh, batches, noise=(7, 0.05))
    b = inference.predict_rows(predict, variables, mesh, batches, noise=(7, 0.05))
    c = inference.predict_rows(predict, variables, mesh, batches, noise=(8, 0.05))
    assert a["view_features"].shape == a["features"].shape == (6, 12, 8) and a["view_predictions"].shape == (6, 12)
    for key in ("view_features", "view_predictions"):
        np.testing.assert_array_equal(a[key], b[key])
        assert not np.allclose(a[key], c[key])
    assert not np.allclose(a["view_predictions"], a["predictions"])
    clean = inference.predict_rows(predict, variables, mesh, batches)
    np.testing.assert_array_equal(a["predictions"], clean["predictions"])  # the clean rows are unchanged
    assert "view_predictions" not in clean
