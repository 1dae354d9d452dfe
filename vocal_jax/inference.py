"""Inference with the stacked model: features and predictions for many pairs, on all devices.

Used by the periodic validation in :mod:`vocal_jax.loop` and by ``vocal-jax eval``.
Predictions come out standardised (the units the heads were trained in);
:meth:`vocal_jax.data.pipeline.LabelScale.to_metric`
maps them back with the training split's label statistics before any pose is made.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from vocal_jax.data.pipeline import Batch
from vocal_jax.data.augmentations import mirror_flow
from vocal_jax.lowering import Kernels
from vocal_jax.models import VocalHead, apply_heads
from vocal_jax.parallel import DATA_AXIS, global_batch, to_host

Predict = Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]


def make_predict(mesh: Mesh, model: VocalHead, *, kernels: Kernels) -> Predict:
    """Jitted ``(variables, flow (B, S, S, 2)) → (features (6, B, D), predictions (6, B))``.

    Batch norm uses the running averages; ``flow`` is sharded along the batch over ``mesh``;
    ``kernels`` gives the head strategy and compiler options.
    """

    def local(variables: Any, flow: jax.Array) -> tuple[jax.Array, jax.Array]:
        f, p, _ = apply_heads(model, variables, flow, train=False, strategy=kernels.strategy)
        return f, p

    sharded = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(DATA_AXIS)), out_specs=(P(None, DATA_AXIS), P(None, DATA_AXIS)))
    return jax.jit(sharded, compiler_options=kernels.compiler_options)


def predict_rows(
    predict: Predict,
    variables: Any,
    mesh: Mesh,
    batches: Iterable[tuple[Batch, int]],
    *,
    noise: tuple[int, float] | None = None,
    mirror: bool = False,
    keep_features: bool = True,
) -> dict[str, np.ndarray]:
    """Run ``predict`` over padded global batches and keep the valid rows.

    Args:
      predict: from :func:`make_predict`.
      variables: ``{"params", "batch_stats"}`` (stacked).
      mesh: the device mesh; each process feeds its share of every global batch.
      batches: ``(batch, valid)`` pairs as :func:`vocal_jax.data.pipeline.fixed_batches` yields.
      noise: ``(seed, sigma)``: also predict on a noisy view of each flow (host-drawn, seeded),
        for a validation loss with the training loss's two-view structure.
      mirror: also predict on each flow's left–right mirror (:func:`vocal_jax.data.augmentations.mirror_flow`),
        for the mirror average of docs/conventions.md §9 (its features are not kept).
      keep_features: False drops the features (footage of any length: memory stays small).

    Returns:
      ``{"features": (6, n, D), "predictions": (6, n), "labels": (n, 6)}`` (+ ``"view_features"``,
      ``"view_predictions"`` with ``noise``; ``"mirror_predictions"`` (6, n), the mirrored
      windows' predictions as the heads give them, not mirrored back, with ``mirror``);
      predictions standardised. Without labels in the batches (footage), no ``"labels"``;
      without batches, an empty dict.
    """
    count, index = jax.process_count(), jax.process_index()
    rng = np.random.default_rng(noise[0]) if noise else None
    out: dict[str, list[np.ndarray]] = {
        k: [] for k in ("features", "predictions", "labels", "view_features", "view_predictions", "mirror_predictions")
    }
    for batch, valid in batches:
        local = len(batch["flow"]) // count
        rows = slice(index * local, (index + 1) * local)
        inputs = [("", batch["flow"])]
        if rng is not None:
            inputs.append(("view_", batch["flow"] + rng.normal(scale=noise[1], size=batch["flow"].shape).astype(np.float32)))
        if mirror:
            inputs.append(("mirror_", mirror_flow(batch["flow"])))
        for prefix, flow in inputs:
            (x,) = global_batch(mesh, flow[rows])
            f, p = predict(variables, x)
            if keep_features and prefix != "mirror_":
                out[prefix + "features"].append(to_host(f)[:, :valid])
            out[prefix + "predictions"].append(to_host(p)[:, :valid])
        if "label" in batch:
            out["labels"].append(batch["label"][:valid])
    result = {k: np.concatenate(v, axis=0 if k == "labels" else 1) for k, v in out.items() if v}
    return result
