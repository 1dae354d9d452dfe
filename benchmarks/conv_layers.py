"""Every convolution shape of one ResNet-18 head, fwd+bwd, under each CPU lowering (GFLOP/s).

The lowerings compared: XLA's convolution on YNNPACK (jaxlib's default on CPU), XLA's
convolution on its own Eigen kernels (``lowering.CPU.compiler_options``: what the project uses on
CPU), and the patch-matrix product ``lowering.patches_conv``. ``--parts`` splits the Eigen
figure into forward, input gradient and weight gradient. This is the table behind the
choice in ``vocal_jax.models`` (benchmarks/RESULTS.md, "train_step").

    python benchmarks/conv_layers.py --size 224 --rows 16
    python benchmarks/conv_layers.py --size 224 --rows 16 --parts
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Callable, Sequence
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax import lowering  # noqa: E402

DN = ("NHWC", "HWIO", "NHWC")
LOWERINGS: dict[str, dict[str, str] | None] = {"ynnpack": None, "eigen": lowering.CPU.compiler_options}


def layers(size: int, width: int) -> list[tuple[int, int, int, int, int, int, bool]]:
    """(input side, cin, cout, kernel, stride, count in a head, input gradient needed)."""
    s1 = -(-size // 4)
    out = [(size, 2, width, 7, 2, 1, False)]  # the stem: no gradient w.r.t. the flow
    for i in range(4):
        c, h = width * 2**i, -(-s1 // 2**i)
        if i == 0:
            out.append((h, c, c, 3, 1, 4, True))
        else:
            out += [(h * 2, c // 2, c, 3, 2, 1, True), (h * 2, c // 2, c, 1, 2, 1, True), (h, c, c, 3, 1, 3, True)]
    return out


def _conv(kind: str, k: int, s: int) -> Callable[[jax.Array, jax.Array], jax.Array]:
    pad = [(3, 3), (3, 3)] if k == 7 else "SAME"
    if kind == "patches":
        return lambda x, w: lowering.patches_conv(x, w, (s, s), pad)
    return lambda x, w: lax.conv_general_dilated(x, w, (s, s), pad, dimension_numbers=DN)


def _programs(fn: Callable, input_grad: bool, parts: bool) -> dict[str, Callable]:
    def fwd_bwd(x: jax.Array, w: jax.Array, dy: jax.Array) -> Any:
        out, vjp = jax.vjp(fn, x, w)
        gx, gw = vjp(dy)
        return (out, gx, gw) if input_grad else (out, gw)

    progs = {"fwd+bwd": fwd_bwd}
    if parts:
        progs["fwd"] = lambda x, w, dy: fn(x, w)
        progs["wgrad"] = lambda x, w, dy: jax.vjp(lambda v: fn(x, v), w)[1](dy)[0]
        if input_grad:
            progs["igrad"] = lambda x, w, dy: jax.vjp(lambda u: fn(u, w), x)[1](dy)[0]
    return progs


def run(args: argparse.Namespace) -> dict[str, Any]:
    rows, totals = [], {}
    for h, cin, cout, k, s, count, input_grad in layers(args.size, args.width):
        x = jax.random.normal(jax.random.key(0), (args.rows, h, h, cin))
        w = jax.random.normal(jax.random.key(1), (k, k, cin, cout)) * 0.01
        dy = jax.random.normal(jax.random.key(2), jax.eval_shape(_conv("xla", k, s), x, w).shape)
        macs = float(np.prod(dy.shape)) * k * k * cin
        row: dict[str, Any] = {"layer": f"{h}² {k}×{k}/{s} {cin}→{cout}", "count": count}
        variants = [("ynnpack", "xla"), ("eigen", "xla"), ("patches", "patches")]
        for name, kind in variants:
            progs = _programs(_conv(kind, k, s), input_grad, args.parts and name == "eigen")
            for part, prog in progs.items():
                options = LOWERINGS.get(name, LOWERINGS["ynnpack"]) if name != "patches" else LOWERINGS["eigen"]
                f = jax.jit(prog, compiler_options=options)
                t = harness.time_call(lambda: f(x, w, dy), repeats=args.repeats, warmup=1)
                mult = {"fwd+bwd": 3 if input_grad else 2}.get(part, 1)
                key = name if part == "fwd+bwd" else f"{name} {part}"
                row[key] = 2 * macs * mult / t.min_s / 1e9
                if part == "fwd+bwd":
                    row[f"{name}_ms"] = 1e3 * t.min_s
                    totals[name] = totals.get(name, 0.0) + count * 1e3 * t.min_s
        rows.append(row)
    cols = [("layer", "layer", "s"), ("count", "×", "d"), ("ynnpack", "YNNPACK", ".0f"), ("eigen", "Eigen", ".0f"), ("patches", "patches", ".0f")]
    if args.parts:
        cols += [("eigen fwd", "Eigen fwd", ".0f"), ("eigen igrad", "igrad", ".0f"), ("eigen wgrad", "wgrad", ".0f")]
    return {"config": {k: v for k, v in vars(args).items() if k != "json"}, "layers": rows, "head_total_ms": totals,
            "table": harness.format_table(rows, cols)}


def report(payload: dict[str, Any]) -> str:
    c = payload["config"]
    return "\n".join([
        f"{c['size']}², width {c['width']}, {c['rows']} rows, GFLOP/s from the fastest of {c['repeats']} (fwd+bwd: fwd + the gradients)",
        payload["table"],
        f"one head's convolutions, ms: { {k: round(v) for k, v in payload['head_total_ms'].items()} }",
    ])


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--rows", type=int, default=16, help="rows per head (2 × the batch: flows and views)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--parts", action="store_true", help="also forward, input and weight gradient apart (Eigen)")
    return harness.main(p, run, report, argv, packages=("jax", "jaxlib"))


if __name__ == "__main__":
    main()
