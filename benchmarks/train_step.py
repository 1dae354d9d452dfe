"""Samples/s of the real six-head training step, against its PyTorch twin in the same run.

The JAX side is the project's own code path: ``vocal_jax.train.make_train_step`` on
``vocal_jax.models.VocalHead`` (six stacked ResNet-18 + MLP heads, the batch and its noisy
view through every head, SupRNC, AdamW with per-head clipping), state built by
``create_train_state``, inputs placed by ``global_batch``. With ``--torch`` the PyTorch twin
of ``benchmarks/torch_twin.py`` (same model, loss, optimizer; parameter counts checked) is
timed in the same process, interleaved round by round so both see the same machine load.

Figures: median step time over all rounds (warm-up and compilation excluded), samples/s =
batch / step time (a sample is one flow pair; each step also runs its noisy view), the
fastest repeat, the ratio JAX ÷ torch of samples/s, model FLOPs (convolutions and dense
layers, 3× the forward for forward + backward) and, with ``--peak``, the model FLOP
utilisation against a measured matrix-multiply rate at the compute dtype.

    python benchmarks/train_step.py --size 64 --batch 16 --torch --json out.json
    python benchmarks/train_step.py --size 224 --batch 8 --torch
    python benchmarks/train_step.py --device gpu --size 224 --batch 64 --dtype bfloat16 --torch --torch-compile --peak

Exploration knobs (not needed for the headline figures): ``--lowering xla`` runs XLA's own
convolutions and max-pool on CPU too (the pre-fix behaviour), ``--head-strategy vmap`` runs
the heads under ``jax.vmap`` (grouped convolutions), ``--compare-strategy S`` times the step
under head strategy S too, in the same interleaved rounds, ``--xla-option KEY=VALUE`` compiles the
step with an XLA option, ``--profile N`` prints the N costliest XLA operations of one step.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import os
import pathlib
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, get_args

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax import lowering, models, paper, state, train  # noqa: E402
from vocal_jax.parallel import global_batch, make_mesh, replicated  # noqa: E402

TEMPERATURE, L1_WEIGHT, SIGMA = paper.TEMPERATURE, paper.L1_WEIGHT, paper.AUGMENT_SIGMA
LEARNING_RATE, WARMUP_STEPS, TOTAL_STEPS = 1e-3, 10, 10_000
WEIGHT_DECAY, GRAD_CLIP = 1e-4, 1.0
STAGE_SIZES = (2, 2, 2, 2)
BACKWARD_FACTOR = 3  # forward + backward ≈ 3 forwards (the usual model-FLOP convention)
PEAK_MATMUL_SIZE = {"cpu": 2048, "gpu": 8192}
PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy", "torch")


# ---------------------------------------------------------------------------------------------
# Work per step.


def forward_flops(*, size: int, width: int, decoder: Sequence[int], stage_sizes: Sequence[int] = STAGE_SIZES) -> int:
    """FLOPs of one head's forward pass on one (size, size, 2) flow: convolutions + dense layers.

    Full windows are counted at every output position ("SAME" padding included), 2 FLOPs per
    multiply-add; batch norm, ReLU and pooling are left out (well under 1%).

    >>> forward_flops(size=224, width=64, decoder=(256, 128)) / 1e9  # ResNet-18 on 2 channels
    3.548774656
    """
    out = -(-size // 2)
    macs = out * out * 7 * 7 * 2 * width  # stem
    side = -(-out // 2)  # max-pool
    cin = width
    for i, blocks in enumerate(stage_sizes):
        cout = width * 2**i
        for j in range(blocks):
            stride = 2 if i > 0 and j == 0 else 1
            side = -(-side // stride)
            macs += side * side * 9 * (cin * cout + cout * cout)
            if cin != cout or stride != 1:
                macs += side * side * cin * cout  # 1×1 projection
            cin = cout
    for units in (*decoder, 1):
        macs += cin * units
        cin = units
    return 2 * macs


def step_flops(*, size: int, batch: int, width: int, decoder: Sequence[int], heads: int) -> float:
    """Model FLOPs of one training step: every head, 2·batch rows (flows and views), fwd + bwd."""
    return float(BACKWARD_FACTOR * heads * 2 * batch * forward_flops(size=size, width=width, decoder=decoder))


# ---------------------------------------------------------------------------------------------
# The JAX step.


def _state(model: models.VocalHead, tx: Any, *, size: int, mesh: Any, heads: int) -> state.TrainState:
    """The project's train state; for ``heads`` ≠ 6 the same construction with H stacked heads."""
    if heads == models.NUM_HEADS:
        return state.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=size, mesh=mesh)
    init_key, step_key = jax.random.split(jax.random.PRNGKey(0))
    variables = models.init_heads(model, init_key, size, heads=heads)
    ts = state.TrainState(
        step=jnp.zeros((), jnp.int32), params=variables["params"], batch_stats=variables["batch_stats"],
        opt_state=tx.init(variables["params"]), key=step_key,
    )
    return jax.device_put(ts, replicated(mesh))


def jax_step(
    *, size: int, batch: int, width: int, decoder: Sequence[int], heads: int, dtype: str,
    lowering_name: str | None = None, strategy: str | None = None, xla_options: dict[str, Any] | None = None, seed: int = 0,
) -> Callable[[], Any]:
    """A no-argument call that runs one real training step (state carried between calls)."""
    rng = np.random.default_rng(seed)
    flow_np = rng.normal(size=(batch, size, size, 2)).astype(np.float32)
    label_np = rng.normal(size=(batch, heads)).astype(np.float32)
    mesh = make_mesh()
    kernels = {"cpu": lowering.CPU, "xla": lowering.XLA}[lowering_name] if lowering_name else lowering.for_backend()
    if strategy:
        kernels = dataclasses.replace(kernels, strategy=strategy)
    # --xla-option adds to (or overrides) the options the project compiles the step with.
    kernels = dataclasses.replace(kernels, compiler_options={**(kernels.compiler_options or {}), **(xla_options or {})} or None)
    model = models.VocalHead(width=width, decoder=tuple(decoder), dtype=jnp.dtype(dtype), conv=kernels.conv, pool=kernels.pool)
    tx = state.make_optimizer(
        state.make_schedule(learning_rate=LEARNING_RATE, warmup_steps=WARMUP_STEPS, total_steps=TOTAL_STEPS),
        weight_decay=WEIGHT_DECAY, grad_clip=GRAD_CLIP,
    )
    box = [_state(model, tx, size=size, mesh=mesh, heads=heads)]
    flow, label = global_batch(mesh, flow_np, label_np)
    step = train.make_train_step(mesh, model, tx, kernels=kernels, temperature=TEMPERATURE, weight=L1_WEIGHT, sigma=SIGMA)
    compiled = step.lower(box[0], flow, label).compile()

    def run() -> list[Any]:
        box[0], metrics = compiled(box[0], flow, label)
        return jax.tree_util.tree_leaves((box[0], metrics))

    return run


def jax_param_count(*, size: int, width: int, decoder: Sequence[int]) -> int:
    """Parameters of one JAX head (shapes only, nothing allocated)."""
    model = models.VocalHead(width=width, decoder=tuple(decoder))
    shapes = jax.eval_shape(lambda k: models.init_heads(model, k, size, heads=1), jax.random.key(0))
    return models.head_param_count(shapes["params"])


# ---------------------------------------------------------------------------------------------
# The PyTorch twin.


def torch_step(
    *, size: int, batch: int, width: int, decoder: Sequence[int], heads: int, dtype: str, device: str,
    compile_model: bool = False, seed: int = 0,
) -> tuple[Callable[[], Any], Callable[[Any], Any], int]:
    """(step call, sync, parameters of one head) of the PyTorch twin on the same inputs."""
    import torch

    from benchmarks import torch_twin

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    torch_device = "cuda" if device == "gpu" else "cpu"
    flow = torch.from_numpy(rng.normal(size=(batch, size, size, 2)).astype(np.float32)).to(torch_device)
    label = torch.from_numpy(rng.normal(size=(batch, heads)).astype(np.float32)).to(torch_device)
    twin = torch_twin.TorchTwin(width=width, decoder=tuple(decoder), heads=heads).to(torch_device)
    step = torch_twin.make_torch_step(
        twin, learning_rate=LEARNING_RATE, warmup_steps=WARMUP_STEPS, total_steps=TOTAL_STEPS,
        weight_decay=WEIGHT_DECAY, grad_clip=GRAD_CLIP, temperature=TEMPERATURE, weight=L1_WEIGHT, sigma=SIGMA,
        autocast_dtype=torch.bfloat16 if dtype == "bfloat16" else None, compile_model=compile_model,
    )
    sync = (lambda r: torch.cuda.synchronize()) if torch_device == "cuda" else (lambda r: r)
    return (lambda: step(flow, label)), sync, torch_twin.parameter_count(twin.heads[0])


# ---------------------------------------------------------------------------------------------
# Measurements.


def matmul_rate(dtype: str, *, n: int, repeats: int = 5) -> float:
    """FLOP/s of an n×n×n JAX matrix product at ``dtype`` on the default device (the peak used for MFU)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.dtype(dtype))
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.dtype(dtype))
    f = jax.jit(lambda a, b: a @ b)
    t = harness.time_call(lambda: f(a, b), repeats=repeats, warmup=2)
    return 2.0 * n**3 / t.min_s


def profile_step(fn: Callable[[], Any], *, top: int, calls: int = 2) -> list[dict[str, Any]]:
    """The ``top`` costliest XLA operations of ``fn`` (a compiled step), grouped by kind.

    Thunk times from a ``jax.profiler`` trace, summed per operation kind (``ynn_fusion.12`` →
    ``ynn_fusion``) and divided by ``calls``; two threads run thunks at once, so the column
    sums to more than the wall time.
    """
    harness.block(fn())
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(calls):
                harness.block(fn())
        trace = next(pathlib.Path(tmp).rglob("*.trace.json.gz"))
        events = json.load(gzip.open(trace))["traceEvents"]
    kinds: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith("$") or any(s in name for s in ("ThunkExecutor", "Slinky", "Pjit", "PjRt", "Execute")):
            continue
        kind = name.split(".")[0]
        kinds[kind] += e.get("dur", 0)
        counts[kind] += 1
    return [{"op": k, "ms_per_step": us / calls / 1e3, "count": counts[k] // calls} for k, us in kinds.most_common(top)]


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Builds the steps, times them in interleaved rounds and returns the JSON payload."""
    if args.device == "gpu" and jax.default_backend() != "gpu":
        raise SystemExit(f"--device gpu: JAX sees no GPU (backend {jax.default_backend()!r}); install jax[cuda12]")
    threads = args.threads or len(os.sched_getaffinity(0))
    common = dict(size=args.size, batch=args.batch, width=args.width, decoder=args.decoder, heads=args.heads, dtype=args.dtype)
    xla_options = dict(kv.split("=", 1) for kv in args.xla_option)
    impls: dict[str, tuple[Callable[[], Any], Callable[[Any], Any]]] = {
        "jax": (jax_step(**common, lowering_name=args.lowering, strategy=args.head_strategy, xla_options=xla_options), harness.block)
    }
    params = {"jax": jax_param_count(size=args.size, width=args.width, decoder=args.decoder)}
    for strategy in args.compare_strategy:  # the same step under other head strategies, in the same rounds
        impls[f"jax:{strategy}"] = (jax_step(**common, lowering_name=args.lowering, strategy=strategy, xla_options=xla_options), harness.block)
        params[f"jax:{strategy}"] = params["jax"]
    if args.torch or args.torch_compile:
        import torch

        if args.device == "cpu":
            torch.set_num_threads(threads)
        variants = ([("torch", False)] if args.torch else []) + ([("torch_compile", True)] if args.torch_compile else [])
        for name, compiled in variants:
            fn, sync, params[name] = torch_step(**common, device=args.device, compile_model=compiled)
            impls[name] = (fn, sync)
        if any(p != params["jax"] for p in params.values()):
            raise SystemExit(f"parameter counts of one head differ: {params}")
    flops = step_flops(size=args.size, batch=args.batch, width=args.width, decoder=args.decoder, heads=args.heads)
    times: dict[str, list[harness.Timing]] = {name: [] for name in impls}
    for r in range(args.rounds):
        for name, (fn, sync) in impls.items():
            # The first round's warm-up also compiles (JAX) or autotunes (torch.compile).
            times[name].append(harness.time_call(fn, repeats=args.repeats, warmup=args.warmup + (r == 0), sync=sync))
    payload: dict[str, Any] = {"config": {**vars(args), "threads": threads, "step_flops": flops}}
    peak = matmul_rate(args.dtype, n=PEAK_MATMUL_SIZE[args.device]) if args.peak else None
    for name, ts in times.items():
        median = float(np.median([t.median_s for t in ts]))
        best = min(t.min_s for t in ts)
        payload[name] = {
            "samples_per_s": args.batch / median, "step_s_median": median, "step_s_min": best,
            "samples_per_s_best": args.batch / best, "round_medians_s": [t.median_s for t in ts],
            "model_tflops_per_s": flops / median / 1e12, "params_per_head": params[name],
        }
        if peak:
            payload[name]["mfu"] = flops / median / peak
    if "torch" in payload:
        payload["ratio"] = payload["jax"]["samples_per_s"] / payload["torch"]["samples_per_s"]
        payload["ratio_best"] = payload["jax"]["samples_per_s_best"] / payload["torch"]["samples_per_s_best"]
    if "torch_compile" in payload:
        payload["ratio_vs_compile"] = payload["jax"]["samples_per_s"] / payload["torch_compile"]["samples_per_s"]
    if peak:
        payload["peak_matmul_tflops_per_s"] = peak / 1e12
    if args.profile:
        payload["jax_profile"] = profile_step(impls["jax"][0], top=args.profile)
    payload["machine"] = harness.machine_info(PACKAGES)
    payload["machine"]["threads"] = {"torch": threads if len(impls) > 1 else None, "jax": "XLA default: one per usable core"}
    return payload


def report(payload: dict[str, Any]) -> str:
    """The printed table."""
    base = payload.get("torch", {}).get("samples_per_s")
    rows = []
    for name in ("jax", *(f"jax:{s}" for s in payload["config"].get("compare_strategy", ())), "torch", "torch_compile"):
        if name in payload:
            p = payload[name]
            rows.append({
                "impl": name, "sps": p["samples_per_s"], "best": p["samples_per_s_best"], "ms": 1e3 * p["step_s_median"],
                "tflops": p["model_tflops_per_s"], "mfu": p.get("mfu"), "x": p["samples_per_s"] / base if base else None,
            })
    cols = [("impl", "impl", "s"), ("sps", "samples/s", ".2f"), ("best", "best repeat", ".2f"), ("ms", "step ms", ".0f"),
            ("tflops", "model TFLOP/s", ".3f"), ("mfu", "MFU", ".1%"), ("x", "× torch", ".2f")]
    c = payload["config"]
    head = (f"{c['heads']} heads, width {c['width']}, {c['size']}×{c['size']}, batch {c['batch']} (+ views), {c['dtype']}, "
            f"{c['device']}, {c['rounds']} rounds × {c['repeats']} repeats, load {payload['machine']['load_average_1m']}")
    text = head + "\n" + harness.format_table(rows, cols)
    for strategy in c.get("compare_strategy", ()):
        text += f"\njax ÷ jax:{strategy} (samples/s, median of the rounds): {payload['jax']['samples_per_s'] / payload[f'jax:{strategy}']['samples_per_s']:.2f}×"
    for p in payload.get("jax_profile", []):
        text += f"\n  {p['ms_per_step']:9.1f} ms  ×{p['count']:<4d} {p['op']}"
    return text


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--size", type=int, default=64, help="input side S (64 or 224)")
    p.add_argument("--batch", type=int, default=16, help="flows per step (each with its noisy view)")
    p.add_argument("--width", type=int, default=64, help="ResNet width (64 in the paper)")
    p.add_argument("--decoder", type=lambda s: tuple(int(u) for u in s.split(",")), default=(256, 128), help="hidden units, e.g. 256,128")
    p.add_argument("--heads", type=int, default=models.NUM_HEADS)
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="compute dtype (parameters, loss stay float32)")
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--torch", action="store_true", help="also time the PyTorch twin (eager)")
    p.add_argument("--torch-compile", action="store_true", help="also time the twin under torch.compile")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: the usable cores, as XLA)")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds (each impl timed once per round)")
    p.add_argument("--repeats", type=int, default=3, help="timed steps per impl per round")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps per round (round 1: one more)")
    p.add_argument("--peak", action="store_true", help="measure the matmul rate at --dtype and report MFU")
    p.add_argument("--lowering", choices=("xla", "cpu"), default=None, help="model lowering (default: the backend's)")
    p.add_argument("--head-strategy", choices=get_args(lowering.HeadStrategy), default=None, help="how the heads run (default: the backend's)")
    p.add_argument("--compare-strategy", action="append", default=[], choices=get_args(lowering.HeadStrategy), metavar="S",
                   help="also time the JAX step with head strategy S in the same rounds (repeatable; rows jax:S)")
    p.add_argument("--xla-option", action="append", default=[], metavar="KEY=VALUE", help="XLA compile option for the JAX step")
    p.add_argument("--profile", type=int, default=0, metavar="N", help="print the N costliest XLA ops of a JAX step")
    return harness.main(p, run, report, argv)


if __name__ == "__main__":
    main()
