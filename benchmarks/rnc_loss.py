"""Benchmark of vocal_jax.rnc_loss against the reference Rank-N-Contrast loop, in one run.

Three implementations of the same number, on the same inputs (features N(0, 1), labels in
multiples of 1/4 so that ties are common):

- ``vocal_jax``: :func:`vocal_jax.rnc_loss.rnc_loss` (sorted rows, O(n² log n)).
- ``jax_loop``: a JAX port of the reference code's structure: an n×n×d difference tensor for
  the distances, then a loop over the n−1 positives (``lax.fori_loop``), O(n³). Its norm is
  made safe at zero distance; the literal port has NaN gradients on the diagonal.
- ``torch_loop``: a PyTorch twin of the reference loop (Zha et al., NeurIPS 2023), when
  torch is installed (``pip install torch==2.13.0``).

Plus ``vocal_jax_vmap6``: six heads at once under ``jax.vmap``, the training layout.

For each n: forward and forward+backward medians (warm-up excluded; the fastest repeat too,
the least disturbed one on a shared machine), the peak rise of the
process's resident memory during a forward+backward call (CPU), XLA's temp buffer bytes for
the JAX versions, and the loss agreement with ``vocal_jax``. At n = 512 a head-to-head also
alternates ours and the torch loop call by call, so that both see the same load. The
reference loops stop at
``--ref-max-n`` (their n×n×d tensor and O(n³) time) and get fewer repeats under
``--ref-budget-s``.

    python benchmarks/rnc_loss.py                       # CPU, n = 64 … 4096, d = 512
    python benchmarks/rnc_loss.py --device gpu --json benchmarks/rnc_loss_gpu.json
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax.rnc_loss import rnc_loss  # noqa: E402

DEFAULT_SIZES = (64, 128, 256, 512, 1024, 2048, 4096)
DEFAULT_DIM = 512
DEFAULT_REF_MAX_N = 1024  # the reference loops' n×n×d tensor is 2 GiB at n = 1024, d = 512
DEFAULT_VMAP_MAX_N = 1024
DEFAULT_REF_BUDGET_S = 60.0
DEFAULT_PAIRS = 9  # head-to-head at RATIO_N: ours and the torch loop alternated call by call
# Pause before each head-to-head call: a thread pool that has just finished keeps spinning
# for a while (OpenMP's, XLA's), and would slow down the other framework's next call.
SETTLE_S = 0.5
TEMPERATURE = 2.0
HEADS = 6
RATIO_N = 512  # the target: forward+backward at n = 512 against the torch loop
SCALING_SPAN = (512, 4096)  # the n^k exponent is fitted between these two sizes
LABEL_STEP = 0.25  # labels are multiples of this: many exact ties


# --------------------------------------------------------------------------- reference ports
def jax_loop_loss(features: jax.Array, labels: jax.Array, temperature: float = TEMPERATURE) -> jax.Array:
    """The reference algorithm in JAX: n×n×d differences, then one pass per positive."""
    n = features.shape[0]
    diff = features[:, None, :] - features[None, :, :]
    sq = jnp.sum(diff * diff, axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    logits = -jnp.where(sq > 0, jnp.sqrt(safe), 0.0) / temperature
    logits = logits - jax.lax.stop_gradient(jnp.max(logits, axis=1, keepdims=True))
    label_diffs = jnp.abs(labels[:, None] - labels[None, :])
    # Drop the diagonal: row i keeps columns j ≠ i, an (n, n−1) layout like the reference.
    off = jnp.arange(n - 1)[None, :] + (jnp.arange(n - 1)[None, :] >= jnp.arange(n)[:, None])
    logits = jnp.take_along_axis(logits, off, axis=1)
    label_diffs = jnp.take_along_axis(label_diffs, off, axis=1)
    exp_logits = jnp.exp(logits)

    def positive(k: int, total: jax.Array) -> jax.Array:
        pos_diff = jax.lax.dynamic_slice_in_dim(label_diffs, k, 1, axis=1)
        neg_mask = (label_diffs >= pos_diff).astype(logits.dtype)
        pos_logits = jax.lax.dynamic_index_in_dim(logits, k, axis=1, keepdims=False)
        log_prob = pos_logits - jnp.log(jnp.sum(neg_mask * exp_logits, axis=1))
        return total - jnp.sum(log_prob) / (n * (n - 1))

    return jax.lax.fori_loop(0, n - 1, positive, jnp.zeros((), logits.dtype))


def torch_loop_loss(features: Any, labels: Any, temperature: float = TEMPERATURE) -> Any:
    """A PyTorch twin of the reference loop: (n, n−1) matrices, a Python loop over positives."""
    import torch

    n = features.shape[0]
    diff = features[:, None, :] - features[None, :, :]
    logits = -diff.norm(2, dim=-1) / temperature
    logits = logits - logits.max(dim=1, keepdim=True)[0].detach()
    label_diffs = (labels[:, None] - labels[None, :]).abs()
    off = ~torch.eye(n, dtype=torch.bool, device=features.device)
    logits = logits.masked_select(off).view(n, n - 1)
    label_diffs = label_diffs.masked_select(off).view(n, n - 1)
    exp_logits = logits.exp()
    total = features.new_zeros(())
    for k in range(n - 1):
        neg_mask = (label_diffs >= label_diffs[:, k : k + 1]).to(logits.dtype)
        log_prob = logits[:, k] - torch.log((neg_mask * exp_logits).sum(dim=-1))
        total = total - (log_prob / (n * (n - 1))).sum()
    return total


# --------------------------------------------------------------------------- measurement
def _inputs(n: int, dim: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(n, dim)).astype(np.float32)
    labels = (np.round(rng.normal(size=(n,)) * 2.0 / LABEL_STEP) * LABEL_STEP).astype(np.float32)
    return features, labels


def _timings(fwd: harness.Timing, fwd_bwd: harness.Timing) -> dict[str, Any]:
    """The row's timing columns: medians, fastest repeats, repeats, peak RSS of forward+backward."""
    return {"fwd_s": fwd.median_s, "fwd_bwd_s": fwd_bwd.median_s, "fwd_min_s": fwd.min_s, "fwd_bwd_min_s": fwd_bwd.min_s,
            "repeats": fwd_bwd.repeats, "peak_rss_bytes": fwd_bwd.peak_rss_bytes}


def _jax_case(
    fn: Callable[..., jax.Array], args: tuple[jax.Array, ...], *, gpu: bool, **timing: Any
) -> dict[str, Any]:
    """Times forward and forward+backward of a JAX loss (gradient w.r.t. the first argument)."""
    fwd = jax.jit(fn)
    fwd_bwd = jax.jit(jax.value_and_grad(fn))
    t_fwd = harness.time_call(lambda: fwd(*args), **timing)
    t_all = harness.time_call(lambda: fwd_bwd(*args), track_memory=not gpu, **timing)
    loss, grad = fwd_bwd(*args)
    memory = harness.xla_memory(fwd_bwd.lower(*args).compile())
    return {
        **_timings(t_fwd, t_all), "xla_temp_bytes": memory["temp_bytes"],
        "loss": float(jnp.sum(loss)), "grad_finite": bool(jnp.all(jnp.isfinite(grad))),
    }


def _torch_case(features: np.ndarray, labels: np.ndarray, *, gpu: bool, **timing: Any) -> dict[str, Any]:
    import torch

    device = "cuda" if gpu else "cpu"
    f = torch.tensor(features, device=device, requires_grad=True)
    y = torch.tensor(labels, device=device)
    sync = (lambda r: torch.cuda.synchronize()) if gpu else (lambda r: r)

    def forward() -> Any:
        with torch.no_grad():
            return torch_loop_loss(f, y)

    def forward_backward() -> Any:
        f.grad = None
        loss = torch_loop_loss(f, y)
        loss.backward()
        return loss

    t_fwd = harness.time_call(forward, sync=sync, **timing)
    if gpu:
        torch.cuda.reset_peak_memory_stats()
    t_all = harness.time_call(forward_backward, sync=sync, track_memory=not gpu, **timing)
    row = {**_timings(t_fwd, t_all), "loss": float(forward_backward().detach()), "grad_finite": bool(torch.isfinite(f.grad).all())}
    if gpu:
        row["device_peak_bytes"] = int(torch.cuda.max_memory_allocated())
    return row


def _torch_available(gpu: bool) -> bool:
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available()) if gpu else True


def run(args: argparse.Namespace) -> dict[str, Any]:
    gpu = args.device == "gpu"
    try:
        device = jax.devices("gpu")[0] if gpu else jax.devices("cpu")[0]
    except RuntimeError as err:
        raise SystemExit(f"benchmarks/rnc_loss.py: --device {args.device}: JAX sees no such device ({err})") from err
    use_torch = not args.no_torch and _torch_available(gpu)
    if not args.no_torch and not use_torch:
        print(f"torch_loop skipped: torch is not installed{' with CUDA' if gpu else ''}", flush=True)
    if use_torch and not gpu:
        import torch

        torch.set_num_threads(len(os.sched_getaffinity(0)))
    machine = harness.machine_info(("jax", "jaxlib", "numpy", "torch"))  # before the load we add
    ours_timing = dict(repeats=args.repeats, warmup=1)
    ref_timing = dict(repeats=args.repeats, warmup=1, budget_s=args.ref_budget_s)
    rows: list[dict[str, Any]] = []
    for n in args.sizes:
        features, labels = _inputs(n, args.dim)
        f = jax.device_put(features, device)
        y = jax.device_put(labels, device)
        ours = {"n": n, "impl": "vocal_jax", **_jax_case(rnc_loss, (f, y), gpu=gpu, **ours_timing)}
        rows.append(ours)
        if n <= args.vmap_max_n:
            # Head h sees the features shifted by h: the same loss (translation invariance), other numbers.
            fh = jnp.broadcast_to(f, (HEADS, *f.shape)) + jnp.arange(HEADS, dtype=f.dtype)[:, None, None]
            yh = jnp.broadcast_to(y, (HEADS, n))
            heads = lambda a, b: jnp.sum(jax.vmap(rnc_loss)(a, b))
            rows.append({"n": n, "impl": f"vocal_jax_vmap{HEADS}", **_jax_case(heads, (fh, yh), gpu=gpu, **ours_timing)})
        if n <= args.ref_max_n:
            rows.append({"n": n, "impl": "jax_loop", **_jax_case(jax_loop_loss, (f, y), gpu=gpu, **ref_timing)})
            if use_torch:
                rows.append({"n": n, "impl": "torch_loop", **_torch_case(features, labels, gpu=gpu, **ref_timing)})
        for row in rows:
            if row["n"] == n:
                row["vs_ours_fwd_bwd"] = row["fwd_bwd_s"] / ours["fwd_bwd_s"]
                reference = ours["loss"] * (HEADS if "vmap" in row["impl"] else 1)
                row["loss_rel_diff"] = abs(row["loss"] - reference) / abs(reference)
        print(harness.format_table([_display(r) for r in rows if r["n"] == n], TABLE_COLUMNS), flush=True)
    summary = _summary(rows)
    if use_torch and RATIO_N in args.sizes and RATIO_N <= args.ref_max_n:
        summary.update(_head_to_head(RATIO_N, args.dim, args.pairs, gpu=gpu, device=device))
    return {
        "benchmark": "rnc_loss",
        "config": {**vars(args), "temperature": TEMPERATURE, "label_step": LABEL_STEP, "dtype": "float32"},
        "machine": machine,
        "rows": rows,
        "summary": summary,
    }


def _head_to_head(n: int, dim: int, pairs: int, *, gpu: bool, device: Any) -> dict[str, Any]:
    """Forward+backward of ours and of the torch loop, alternated call by call, so that both
    see the same load; the ratio of each adjacent pair, summarised."""
    import torch

    features, labels = _inputs(n, dim)
    f, y = jax.device_put(features, device), jax.device_put(labels, device)
    ours = jax.jit(jax.value_and_grad(rnc_loss))
    ft = torch.tensor(features, device="cuda" if gpu else "cpu", requires_grad=True)
    yt = torch.tensor(labels, device=ft.device)
    sync = (lambda r: torch.cuda.synchronize()) if gpu else (lambda r: r)

    def theirs() -> Any:
        ft.grad = None
        loss = torch_loop_loss(ft, yt)
        loss.backward()
        return loss

    ratios = []
    harness.time_call(lambda: ours(f, y), repeats=1)  # compile and warm both
    harness.time_call(theirs, sync=sync, repeats=1)
    for _ in range(pairs):
        time.sleep(SETTLE_S)
        t_ours = harness.time_call(lambda: ours(f, y), repeats=1, warmup=0).median_s
        time.sleep(SETTLE_S)
        t_theirs = harness.time_call(theirs, sync=sync, repeats=1, warmup=0).median_s
        ratios.append(t_theirs / t_ours)
    key = f"speedup_vs_torch_loop_n{n}_fwd_bwd_interleaved"
    return {f"{key}_median": float(np.median(ratios)), f"{key}_min": min(ratios), f"{key}_max": max(ratios)}


def _summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    def pick(impl: str, n: int) -> dict[str, Any] | None:
        return next((r for r in rows if r["impl"] == impl and r["n"] == n), None)

    # Medians, and minima: on a shared machine the fastest repeat is the least disturbed one.
    out: dict[str, Any] = {}
    ours = pick("vocal_jax", RATIO_N)
    for impl in ("torch_loop", "jax_loop"):
        ref = pick(impl, RATIO_N)
        if ours and ref:
            for stat in ("", "_min"):
                key = f"fwd_bwd{stat}_s"
                out[f"speedup_vs_{impl}_n{RATIO_N}_fwd_bwd{stat or '_median'}"] = ref[key] / ours[key]
    lo, hi = (pick("vocal_jax", n) for n in SCALING_SPAN)
    if lo and hi:
        for key in ("fwd_s", "fwd_bwd_s", "fwd_min_s", "fwd_bwd_min_s"):
            out[f"scaling_exponent_{key}_{SCALING_SPAN[0]}_{SCALING_SPAN[1]}"] = math.log(
                hi[key] / lo[key]
            ) / math.log(SCALING_SPAN[1] / SCALING_SPAN[0])
    return out


TABLE_COLUMNS: list[harness.Column] = [
    ("impl", "impl", "s"), ("n", "n", "d"), ("fwd_ms", "fwd ms", ".2f"), ("fwd_bwd_ms", "fwd+bwd ms", ".2f"),
    ("fwd_bwd_min_ms", "(min)", ".2f"), ("vs_ours_fwd_bwd", "× ours", ".1f"), ("repeats", "reps", "d"),
    ("peak_rss_mib", "peak RSS MiB", ".1f"), ("xla_temp_mib", "XLA temp MiB", ".1f"), ("loss_rel_diff", "Δloss rel", ".1e"),
    ("grad_finite", "grad finite", "s"),
]


def _display(row: dict[str, Any]) -> dict[str, Any]:
    mib = lambda b: None if b is None else b / 2**20
    return {
        **row,
        "fwd_ms": row["fwd_s"] * 1e3,
        "fwd_bwd_ms": row["fwd_bwd_s"] * 1e3,
        "fwd_bwd_min_ms": row["fwd_bwd_min_s"] * 1e3,
        "peak_rss_mib": mib(row.get("peak_rss_bytes")),
        "xla_temp_mib": mib(row.get("xla_temp_bytes")),
        "grad_finite": "yes" if row["grad_finite"] else "NO",
    }


def report(results: dict[str, Any]) -> str:
    lines = ["", harness.format_table([_display(r) for r in results["rows"]], TABLE_COLUMNS)]
    return "\n".join(lines + [f"{key}: {value:.3g}" for key, value in results["summary"].items()])


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    p.add_argument("--dim", type=int, default=DEFAULT_DIM)
    p.add_argument("--repeats", type=int, default=harness.DEFAULT_REPEATS)
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--ref-max-n", type=int, default=DEFAULT_REF_MAX_N)
    p.add_argument("--vmap-max-n", type=int, default=DEFAULT_VMAP_MAX_N)
    p.add_argument("--ref-budget-s", type=float, default=DEFAULT_REF_BUDGET_S)
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch loop")
    p.add_argument("--pairs", type=int, default=DEFAULT_PAIRS, help="alternated ours/torch calls at n = 512")
    return harness.main(p, run, report, argv)


if __name__ == "__main__":
    main()
