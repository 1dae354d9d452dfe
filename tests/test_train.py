"""The training step (vocal_jax.train): overfit, bfloat16, traced once, devices and processes
equivalence, the per-head SupRNC. The run around it (resume, NaN) is tests/test_loop.py; the
model's structure tests/test_models.py."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vocal_jax import lowering, models, state, train
from vocal_jax.parallel import global_batch, make_mesh
from vocal_jax.rnc_loss import rnc_loss

REPO = Path(__file__).resolve().parents[1]
KERNELS = lowering.for_backend()
# Two one-block stages: the step's arithmetic is the same for any depth, and a ResNet-18 step
# compiles ~3× longer (tests/test_models.py keeps ResNet-18's structure).
TINY = models.VocalHead(width=16, stage_sizes=(1, 1), decoder=(32, 16), conv=KERNELS.conv, pool=KERNELS.pool)


def _random_batch(seed: int, b: int = 8, size: int = 32):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(b, size, size, 2)).astype(np.float32) * 3, rng.normal(size=(b, 6)).astype(np.float32)


def _overfit_optimizer():
    return state.make_optimizer(state.make_schedule(learning_rate=1e-2, warmup_steps=5, total_steps=300), weight_decay=0.0, grad_clip=0.0)


def _steps_on_one_batch(step, train_state, flow, label, n: int):
    """``n`` steps on one batch; (state, first metrics, last metrics), every step finite."""
    history = []
    for _ in range(n):
        train_state, m = step(train_state, flow, label)
        history.append(jax.device_get(m))
    assert all(bool(h["finite"]) for h in history)
    return train_state, history[0], history[-1]


def test_tiny_batch_overfit():
    """The regression term of every head falls by more than 10×, the total SupRNC loss by 3×.

    A 10× fall of the total is out of reach by construction: each flow and its noisy view share
    a label, so for every pair (i, j) the view of j ties with j in the denominator and the RNC
    term cannot go below (2N − 2)/(2N − 1) · log 2 ≈ 0.65 here (N = 8), from ≈ 1.9 at the start;
    with λ·L1 ≈ 1.6 that bounds the fall of the total at ≈ 5.4×. (Seen: L1 ÷ 700, total ÷ 3.5,
    RNC − 0.9 in every head.)
    """
    mesh = make_mesh()
    tx = _overfit_optimizer()
    ts = state.create_train_state(jax.random.PRNGKey(0), TINY, tx, input_size=32, mesh=mesh, compiler_options=KERNELS.init_compiler_options)
    step = train.make_train_step(mesh, TINY, tx, kernels=KERNELS, temperature=2.0, weight=2.0, sigma=0.05)
    flow, label = global_batch(mesh, *_random_batch(0))
    ts, first, last = _steps_on_one_batch(step, ts, flow, label, 300)
    assert np.all(last["l1"] < first["l1"] / 10), (first["l1"], last["l1"])
    assert last["loss"] < first["loss"] / 3, (first["loss"], last["loss"])
    assert np.all(last["rnc"] < first["rnc"] - 0.5)
    assert int(ts.step) == 300


def test_bfloat16_compute_trains():
    """``model.dtype=bfloat16``: bf16 convolutions, float32 parameters, moments and loss; it learns."""
    model = TINY.clone(dtype=jnp.bfloat16)
    mesh = make_mesh()
    tx = _overfit_optimizer()
    ts = state.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=32, mesh=mesh, compiler_options=KERNELS.init_compiler_options)
    flow, label = global_batch(mesh, *_random_batch(0))
    variables = {"params": ts.params, "batch_stats": ts.batch_stats}
    jaxpr = str(jax.make_jaxpr(lambda v, x: models.apply_heads(model, v, x, train=True, strategy=KERNELS.strategy))(variables, flow))
    convs = [line for line in jaxpr.splitlines() if "conv_general_dilated[" in line]
    assert convs and all("bf16[" in line for line in convs), "every convolution computes in bfloat16"
    features, predictions, _ = models.apply_heads(model, variables, flow, train=False, strategy=KERNELS.strategy)
    assert features.dtype == predictions.dtype == jnp.float32, "outputs handed to the loss in float32"
    step = train.make_train_step(mesh, model, tx, kernels=KERNELS, temperature=2.0, weight=2.0, sigma=0.05)
    ts, first, last = _steps_on_one_batch(step, ts, flow, label, 150)
    assert last["loss"].dtype == np.float32
    for leaf in jax.tree_util.tree_leaves((ts.params, ts.batch_stats, ts.opt_state)):
        assert leaf.dtype in (jnp.float32, jnp.int32), leaf.dtype
    assert np.all(last["l1"] < first["l1"] / 5), (first["l1"], last["l1"])
    assert np.all(last["rnc"] < first["rnc"] - 0.3), (first["rnc"], last["rnc"])


def test_step_is_traced_once():
    mesh = make_mesh()
    tx = _overfit_optimizer()  # the overfit test's program: the compilation cache serves both
    ts = state.create_train_state(jax.random.PRNGKey(0), TINY, tx, input_size=32, mesh=mesh, compiler_options=KERNELS.init_compiler_options)
    step = train.make_train_step(mesh, TINY, tx, kernels=KERNELS, temperature=2.0, weight=2.0, sigma=0.05)
    for seed in range(2):
        ts, _ = step(ts, *global_batch(mesh, *_random_batch(seed)))
    with pytest.raises(train.RetraceError, match="traced again"):
        step(ts, *global_batch(mesh, *_random_batch(0, b=4)))  # a new shape would recompile


# Three steps of the real step on the same global batches, in a fresh process: with
# ``PID N PORT OUT``, process PID of N joins a cluster at 127.0.0.1:PORT first (gloo); every
# device of the cluster (all processes', all local ones) is on the mesh. λ is 0.7 (not the
# paper's 2), so a λ doubled anywhere in the step shows in loss = rnc + λ·l1.
_STEPS_SCRIPT = """
import sys, jax, numpy as np, optax
from vocal_jax.parallel import initialize_distributed
pid, n, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
if n > 1:
    initialize_distributed(f"127.0.0.1:{port}", n, pid)
from vocal_jax import lowering, models, state as state_lib, train
from vocal_jax.parallel import global_batch, make_mesh, to_host
kernels = lowering.for_backend()
model = models.VocalHead(width=4, stage_sizes=(1, 1), decoder=(8, 4), conv=kernels.conv, pool=kernels.pool)
mesh = make_mesh()
# Plain SGD, no clipping: Adam divides by √v, which turns float32 noise in near-zero
# gradients into full-size steps, and per-head clipping to a norm rescales every gradient;
# either would hide what these tests check (the data-parallel arithmetic, the 1/D average).
tx = optax.sgd(0.05)
# The initial state from host values, the same in every run, laid out as flax initialises it
# (LeCun-normal kernels, zero biases, unit batch-norm scales but a zero last scale in each
# block): compiling the jitted initialiser would cost as much as the step itself, and it is
# tests/test_state.py's business, not the data-parallel arithmetic's.
init = np.random.default_rng(1)
def value(path, leaf):
    name = jax.tree_util.keystr(path)
    if "batch_stats" in name:
        x = np.ones(leaf.shape) if name.endswith("['var']") else np.zeros(leaf.shape)
    elif name.endswith("['kernel']"):
        x = init.normal(size=leaf.shape) / np.sqrt(np.prod(leaf.shape[1:-1]))
    elif name.endswith("['scale']"):
        x = np.zeros(leaf.shape) if name.endswith("['BatchNorm_1']['scale']") else np.ones(leaf.shape)
    elif name.endswith(".key"):
        x = np.array([0, 42])
    else:
        x = np.zeros(leaf.shape)
    x = x.astype(leaf.dtype)
    return jax.make_array_from_callback(leaf.shape, leaf.sharding, lambda index: x[index])
abstract = state_lib.abstract_train_state(model, tx, input_size=32, mesh=mesh)
state = jax.tree_util.tree_map_with_path(value, abstract)
step = train.make_train_step(mesh, model, tx, kernels=kernels, temperature=2.0, weight=0.7, sigma=0.05)
rng = np.random.default_rng(0)
logged = {k: [] for k in ("head_loss", "rnc", "l1", "grad_norm", "finite")}
for _ in range(3):
    flow = rng.normal(size=(8, 32, 32, 2)).astype(np.float32)
    label = rng.normal(size=(8, 6)).astype(np.float32)
    rows = slice(pid * 8 // n, (pid + 1) * 8 // n)  # this process's share of the global batch
    state, m = step(state, *global_batch(mesh, flow[rows], label[rows]))
    for k in logged:
        logged[k].append(to_host(m[k]))
leaves = jax.tree_util.tree_leaves((state.params, state.batch_stats))
if pid == 0:
    np.savez(out, loss=np.stack(logged.pop("head_loss")), **{k: np.stack(v) for k, v in logged.items()},
             params=np.concatenate([to_host(x).ravel() for x in leaves]), devices=len(jax.devices()))
"""


def _start_steps(out: Path, *, processes: int = 1, local_devices: int = 1) -> tuple[Path, list[subprocess.Popen]]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={local_devices}")
    port = str(_free_port())
    return out, [subprocess.Popen([sys.executable, "-c", _STEPS_SCRIPT, str(p), str(processes), port, str(out)], env=env, cwd=REPO) for p in range(processes)]


def _finish_steps(started: tuple[Path, list[subprocess.Popen]]) -> dict[str, np.ndarray]:
    out, procs = started
    assert [p.wait(timeout=600) for p in procs] == [0] * len(procs)
    return dict(np.load(out))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _assert_same_training(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for run in (a, b):
        assert run["finite"].all()
        np.testing.assert_allclose(run["loss"], run["rnc"] + 0.7 * run["l1"], rtol=1e-6)  # the script's λ
    np.testing.assert_allclose(b["loss"], a["loss"], rtol=2e-5)
    # The gradient itself (no clipping, plain SGD): D devices average, not sum, their gradients.
    np.testing.assert_allclose(b["grad_norm"], a["grad_norm"], rtol=1e-4)
    # Unclipped steps carry float32 noise in reduction order a little further (seen: 2e-5 in
    # 59 of 272,886 entries); a gradient summed instead of averaged moves them by whole steps.
    np.testing.assert_allclose(b["params"], a["params"], rtol=1e-4, atol=5e-5)


def test_two_devices_equal_one(tmp_path):
    # Both at once: each process compiles its own program, mostly on one core.
    started = _start_steps(tmp_path / "one.npz"), _start_steps(tmp_path / "two.npz", local_devices=2)
    one, two = map(_finish_steps, started)
    assert int(one["devices"]) == 1 and int(two["devices"]) == 2
    _assert_same_training(one, two)


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    started = _start_steps(tmp_path / "one.npz"), _start_steps(tmp_path / "two.npz", processes=2)
    one, two = map(_finish_steps, started)  # one: compiled already by the two-device test (cache)
    assert int(two["devices"]) == 2
    _assert_same_training(one, two)




def test_head_losses_is_rnc_plus_lambda_l1_per_head():
    """Per head h: rnc_loss(features[h], labels[:, h]) + λ · mean |ŷ_h − y_h|, by hand (λ = 0.7)."""
    rng = np.random.default_rng(3)
    n, d, lam = 10, 5, 0.7
    features = rng.normal(size=(6, n, d)).astype(np.float32)
    predictions = rng.normal(size=(6, n)).astype(np.float32)
    labels = (np.round(rng.normal(size=(n, 6)) * 4) / 4).astype(np.float32)  # ties, as with two views
    got = jax.device_get(train.head_losses(features, predictions, labels, temperature=1.5, weight=lam))
    assert {k: v.shape for k, v in got.items()} == {"rnc": (6,), "l1": (6,), "loss": (6,)}
    for h in range(6):
        rnc = float(rnc_loss(features[h], labels[:, h], temperature=1.5))
        l1 = float(np.mean(np.abs(predictions[h].astype(np.float64) - labels[:, h])))
        assert got["rnc"][h] == pytest.approx(rnc, rel=1e-6)
        assert got["l1"][h] == pytest.approx(l1, rel=1e-6)
        assert got["loss"][h] == pytest.approx(rnc + lam * l1, rel=1e-6)
    # The columns are the heads' own DoFs: head 1 does not see head 0's labels.
    assert got["l1"][0] != pytest.approx(float(np.mean(np.abs(predictions[0] - labels[:, 1]))), rel=1e-3)
    # One λ per head (loss.head_weights): head h's loss is its own terms with the h-th λ, and
    # the heads of equal λ are the shared-λ loss's, under jit too.
    lams = (0.7, 0.7, 0.2, 0.7, 3.0, 0.7)
    per = jax.device_get(jax.jit(partial(train.head_losses, temperature=1.5, weight=lams))(features, predictions, labels))
    np.testing.assert_allclose(per["rnc"], got["rnc"], rtol=1e-6)
    np.testing.assert_allclose(per["loss"], got["rnc"] + np.array(lams, np.float32) * got["l1"], rtol=1e-6)
    with pytest.raises(ValueError, match="one λ per head: 6 heads, 5 weights"):
        train.head_losses(features, predictions, labels, temperature=1.5, weight=lams[:5])
