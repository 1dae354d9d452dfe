"""How the training step scales: step time against batch size and against the number of heads.

The step is the project's own (``benchmarks/train_step.jax_step``: six stacked ResNet-18 +
MLP heads, SupRNC, AdamW). Beside each batch size the SupRNC loss of all heads is timed on
its own (``train.head_losses`` forward + gradient on features of the step's shape: H heads ×
2B rows × 8·width), so the table shows the loss's share of the step: the encoders cost O(B),
the Rank-N-Contrast loss O(B² log B) (a sort per anchor), so the share grows with the batch
and the column says from where it matters.

    python benchmarks/scaling.py --json out.json
    python benchmarks/scaling.py --size 224 --batches 8 16 32 64 128 256 --device gpu
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Sequence
from functools import partial
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks import harness  # noqa: E402
from benchmarks.train_step import L1_WEIGHT, PACKAGES, TEMPERATURE, jax_step  # noqa: E402
from vocal_jax import models, train  # noqa: E402


def loss_time(*, batch: int, heads: int, dim: int, repeats: int) -> harness.Timing:
    """Forward + gradient of SupRNC for ``heads`` heads on (heads, 2·batch, dim) features."""
    n = 2 * batch
    keys = jax.random.split(jax.random.key(0), 3)
    features = jax.nn.relu(jax.random.normal(keys[0], (heads, n, dim)))
    predictions = jax.random.normal(keys[1], (heads, n))
    labels = jax.random.normal(keys[2], (n, heads))

    def total(f: jax.Array, p: jax.Array) -> jax.Array:
        return jnp.sum(train.head_losses(f, p, labels, temperature=TEMPERATURE, weight=L1_WEIGHT)["loss"])

    grad = jax.jit(jax.value_and_grad(total, argnums=(0, 1)))
    return harness.time_call(partial(grad, features, predictions), repeats=repeats, warmup=1)


def step_time(*, size: int, batch: int, width: int, heads: int, repeats: int) -> harness.Timing:
    run = jax_step(size=size, batch=batch, width=width, decoder=(256, 128), heads=heads, dtype="float32")
    return harness.time_call(run, repeats=repeats, warmup=2)


def run(args: argparse.Namespace) -> dict[str, Any]:
    dim = 8 * args.width
    by_batch, by_heads = [], []
    for b in args.batches:
        step = step_time(size=args.size, batch=b, width=args.width, heads=models.NUM_HEADS, repeats=args.repeats)
        loss = loss_time(batch=b, heads=models.NUM_HEADS, dim=dim, repeats=args.repeats)
        by_batch.append({"batch": b, "step_s": step.median_s, "per_sample_ms": 1e3 * step.median_s / b,
                         "loss_s": loss.median_s, "loss_share": loss.median_s / step.median_s})
    for h in args.heads:
        step = step_time(size=args.size, batch=args.heads_batch, width=args.width, heads=h, repeats=args.repeats)
        by_heads.append({"heads": h, "step_s": step.median_s, "per_head_s": step.median_s / h})
    base = by_heads[0]["per_head_s"] if by_heads else None
    for row in by_heads:
        row["per_head_vs_first"] = row["per_head_s"] / base
    tables = [
        harness.format_table(by_batch, [("batch", "batch", "d"), ("step_s", "step s", ".3f"), ("per_sample_ms", "ms/sample", ".1f"),
                                        ("loss_s", "SupRNC s", ".4f"), ("loss_share", "loss share", ".1%")]),
        harness.format_table(by_heads, [("heads", "heads", "d"), ("step_s", "step s", ".3f"), ("per_head_s", "s/head", ".3f"),
                                        ("per_head_vs_first", "s/head ÷ first", ".2f")]),
    ]
    return {
        "config": {"size": args.size, "width": args.width, "batches": args.batches, "heads": args.heads,
                   "heads_batch": args.heads_batch, "repeats": args.repeats, "feature_dim": dim},
        "by_batch": by_batch, "by_heads": by_heads, "tables": tables,
    }


def report(payload: dict[str, Any]) -> str:
    c = payload["config"]
    return f"{c['size']}², width {c['width']}, load {payload['machine']['load_average_1m']}\n" + "\n\n".join(payload["tables"])


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--batches", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    p.add_argument("--heads", type=int, nargs="+", default=[1, 2, 3, 6])
    p.add_argument("--heads-batch", type=int, default=16, help="batch of the heads sweep")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu", help="informational: JAX's default device is used")
    return harness.main(p, run, report, argv, packages=PACKAGES)


if __name__ == "__main__":
    main()
