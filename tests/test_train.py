"""The stacked model and the training step: structure, overfit, devices, processes, resume, NaN."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import make_toy_sequence
from vocal_jax import config as config_lib
from vocal_jax import lowering, loop, models, state, train
from vocal_jax.parallel import global_batch, make_mesh

REPO = Path(__file__).resolve().parents[1]
KERNELS = lowering.for_backend()
TINY = models.VocalHead(width=8, decoder=(32, 16), conv=KERNELS.conv, pool=KERNELS.pool)


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy") / "data"
    for k, name in enumerate(("00", "01", "02")):
        make_toy_sequence(root, name, frames=24, seed=k)
    return root


def tiny_config(root: Path, cache: Path, *extra: str):
    cfg = config_lib.load_config("synthetic:runlocal")
    config_lib.apply_overrides(
        cfg,
        [
            f"data.root={root}", f"data.cache={cache}", "data.synthetic.enabled=False",
            "data.train_sequences=00,01", "data.val_sequences=02", "data.test_sequences=02", "data.crop=96",
            "model.width=4", "model.decoder=(8, 4)", "train.log_every=1", *extra,
        ],
    )
    return cfg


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
    variables = models.init_heads(TINY, jax.random.key(1), 32)
    x = jax.random.normal(jax.random.key(2), (5, 32, 32, 2))
    f, p, _ = models.apply_heads(TINY, variables, x, train=False, strategy=KERNELS.strategy)
    assert f.shape == (6, 5, 64) and p.shape == (6, 5)
    assert bool(jnp.all(f >= 0)), "features follow a ReLU and the pool"
    for h in (0, 4):
        one = jax.tree.map(lambda a: a[h], variables)
        fh, ph = TINY.apply(one, x, train=False)
        np.testing.assert_allclose(f[h], fh, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(p[h], ph, rtol=1e-5, atol=1e-6)
    assert not np.allclose(p[0], p[1])
    # The two ways of running the stacked heads agree, in training mode too.
    a = models.apply_heads(TINY, variables, x, train=True, strategy="vmap")
    b = models.apply_heads(TINY, variables, x, train=True, strategy="unroll")
    for u, w in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(u, w, rtol=1e-4, atol=1e-4)


def _random_batch(seed: int, b: int = 8, size: int = 32):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(b, size, size, 2)).astype(np.float32) * 3, rng.normal(size=(b, 6)).astype(np.float32)


def _overfit_optimizer():
    return state.make_optimizer(state.make_schedule(learning_rate=3e-3, warmup_steps=5, total_steps=300), weight_decay=0.0, grad_clip=0.0)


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
    term cannot go below (2N − 2)/(2N − 1) · log 2 ≈ 0.65 here (N = 8), from ≈ 2.1 at the start;
    with λ·L1 ≈ 1.7 that bounds the fall of the total at ≈ 5.7×. (Seen: L1 ÷ 300, total ÷ 3.4.)
    """
    mesh = make_mesh()
    tx = _overfit_optimizer()
    ts = state.create_train_state(jax.random.PRNGKey(0), TINY, tx, input_size=32, mesh=mesh)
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
    ts = state.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=32, mesh=mesh)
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
    ts = state.create_train_state(jax.random.PRNGKey(0), TINY, tx, input_size=32, mesh=mesh)
    step = train.make_train_step(mesh, TINY, tx, kernels=KERNELS, temperature=2.0, weight=2.0, sigma=0.05)
    for seed in range(2):
        ts, _ = step(ts, *global_batch(mesh, *_random_batch(seed)))
    with pytest.raises(train.RetraceError, match="traced again"):
        step(ts, *global_batch(mesh, *_random_batch(0, b=4)))  # a new shape would recompile


# Three steps of the real step on the same global batches, in a fresh process: with
# ``PID N PORT OUT``, process PID of N joins a cluster at 127.0.0.1:PORT first (gloo); every
# device of the cluster (all processes', all local ones) is on the mesh.
_STEPS_SCRIPT = """
import sys, jax, numpy as np, optax
from vocal_jax.parallel import initialize_distributed
pid, n, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
if n > 1:
    initialize_distributed(f"127.0.0.1:{port}", n, pid)
from vocal_jax import lowering, models, state as state_lib, train
from vocal_jax.parallel import global_batch, make_mesh, to_host
kernels = lowering.for_backend()
model = models.VocalHead(width=4, decoder=(8, 4), conv=kernels.conv, pool=kernels.pool)
mesh = make_mesh()
# Plain SGD: Adam divides by √v, which turns float32 noise in near-zero gradients into
# full-size steps and would hide what these tests check (the data-parallel arithmetic).
tx = optax.chain(state_lib.clip_by_head_norm(1.0), optax.sgd(0.05))
state = state_lib.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=32, mesh=mesh)
step = train.make_train_step(mesh, model, tx, kernels=kernels, temperature=2.0, weight=2.0, sigma=0.05)
rng = np.random.default_rng(0)
losses = []
for _ in range(3):
    flow = rng.normal(size=(8, 32, 32, 2)).astype(np.float32)
    label = rng.normal(size=(8, 6)).astype(np.float32)
    rows = slice(pid * 8 // n, (pid + 1) * 8 // n)  # this process's share of the global batch
    state, m = step(state, *global_batch(mesh, flow[rows], label[rows]))
    losses.append(to_host(m["head_loss"]))
leaves = jax.tree_util.tree_leaves((state.params, state.batch_stats))
if pid == 0:
    np.savez(out, loss=np.stack(losses), params=np.concatenate([to_host(x).ravel() for x in leaves]), devices=len(jax.devices()))
"""


def _run_steps(out: Path, *, processes: int = 1, local_devices: int = 1) -> dict[str, np.ndarray]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={local_devices}")
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, "-c", _STEPS_SCRIPT, str(p), str(processes), port, str(out)], env=env, cwd=REPO) for p in range(processes)]
    assert [p.wait(timeout=600) for p in procs] == [0] * processes
    return dict(np.load(out))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _assert_same_training(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    np.testing.assert_allclose(b["loss"], a["loss"], rtol=2e-5)
    np.testing.assert_allclose(b["params"], a["params"], rtol=1e-4, atol=2e-6)


def test_two_devices_equal_one(tmp_path):
    one = _run_steps(tmp_path / "one.npz")
    two = _run_steps(tmp_path / "two.npz", local_devices=2)
    assert int(one["devices"]) == 1 and int(two["devices"]) == 2
    _assert_same_training(one, two)


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    one = _run_steps(tmp_path / "one.npz")  # compiled already by the two-device test (cache)
    two = _run_steps(tmp_path / "two.npz", processes=2)
    assert int(two["devices"]) == 2
    _assert_same_training(one, two)


def _losses(run: Path) -> dict[int, list]:
    out = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if "loss/x" in r:
            out[r["step"]] = [r["loss"]] + [r[f"loss/{n}"] for n in ("x", "y", "z", "roll", "pitch", "yaw")]
    return out


@pytest.mark.slow
def test_exact_resume_after_kill_9(toy_data, tmp_path):
    sets = [f"data.root={toy_data}", f"data.cache={tmp_path / 'cache'}", "data.synthetic.enabled=False", "data.train_sequences=00,01",
            "data.val_sequences=02", "data.test_sequences=02", "data.crop=96", "model.width=4", "model.decoder=(8, 4)",
            "train.steps=12", "train.log_every=1", "train.checkpoint_every=4", "train.eval_every=100"]
    cmd = [sys.executable, "-m", "vocal_jax.cli", "train", "--config", "synthetic:runlocal", "--no-progress"] + [a for s in sets for a in ("--set", s)]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run(cmd + ["--out", str(tmp_path / "straight")], check=True, env=env, cwd=REPO, timeout=600)
    killed = tmp_path / "killed"
    # Slow every step down a little so that the kill lands between checkpoints 4 and 12.
    slow = env | {"PYTHONPATH": str(tmp_path)}
    (tmp_path / "sitecustomize.py").write_text(textwrap.dedent("""
        import time, vocal_jax.loop as t
        real = t.global_batch
        def slow(*a):
            time.sleep(0.5)
            return real(*a)
        t.global_batch = slow
    """))
    proc = subprocess.Popen(cmd + ["--out", str(killed)], env=slow, cwd=REPO)
    deadline = time.time() + 300
    while time.time() < deadline and not (killed / "checkpoints" / "4" / "commit_success.txt").exists() and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    logged = _losses(killed)
    assert 4 <= max(logged) < 12, f"the kill did not land mid-run (logged up to step {max(logged)})"
    subprocess.run(cmd + ["--out", str(killed)], check=True, env=env, cwd=REPO, timeout=600)
    straight, resumed = _losses(tmp_path / "straight"), _losses(killed)
    assert sorted(resumed) == list(range(1, 13))
    assert resumed == straight  # bitwise: the same floats, step by step


def test_nan_stops_training_and_keeps_the_last_good_checkpoint(toy_data, tmp_path, monkeypatch):
    real = loop.pipeline.train_iterator

    class Poisoned:
        """Feeds a NaN pitch label into the 6th batch."""

        def __init__(self, it):
            self.it, self.count = it, 0

        def __next__(self):
            batch = next(self.it)
            self.count += 1
            if self.count == 6:
                batch = dict(batch, label=batch["label"].copy())
                batch["label"][0, 4] = np.nan
            return batch

        def get_state(self):
            return self.it.get_state()

        def set_state(self, s):
            self.it.set_state(s)

    monkeypatch.setattr(loop.pipeline, "train_iterator", lambda ds, **kw: Poisoned(real(ds, **kw)))
    # train.steps as in the resume test: the same program, compiled once for both.
    cfg = tiny_config(toy_data, tmp_path / "cache", "train.steps=12", "train.checkpoint_every=2", "train.eval_every=100")
    with pytest.raises(loop.NonFiniteError, match=r"step 6: non-finite loss or gradient in head\(s\) pitch;.*step 4"):
        loop.train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4]


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.stepz=3"], r"unknown key 'train.stepz' \(known here: .*steps"),
        (["nope.steps=3"], r"unknown key 'nope'"),
        (["train.steps=many"], r"train.steps expects int, got 'many'"),
        (["train.steps"], r"expected KEY=VALUE"),
        (["data.synthetic.enabled=maybe"], r"expects True or False"),
        (["data.train_sequences=00,x1"], r"digit strings like '00'; got 'x1'"),
        (["train.batch_size=7"], r"train.batch_size = 7 is not divisible by the 2 devices"),
        (["data.synthetic.enabled=False", "data.root=/no/such/folder"], r"data.root '/no/such/folder': folder not found"),
        (["data.synthetic.enabled=False", "data.root="], r"data.root is empty"),
        (["data.flow_mode=crop", "model.input_size=64"], r"model.input_size \(64\) must equal data.crop \(224\)"),
        (["data.train_fraction=1.5"], r"train_fraction must be in \(0, 1\]"),
        (["data.synthetic.size=big"], r"WIDTHxHEIGHT"),
    ],
)
def test_bad_config_messages(overrides, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        cfg = config_lib.load_config("synthetic")
        config_lib.apply_overrides(cfg, overrides)
        config_lib.validate(cfg, device_count=2)


def test_cli_reports_errors_in_one_line(capsys, tmp_path):
    from vocal_jax import cli

    assert cli.main(["train", "--config", str(tmp_path / "missing.py")]) == 2
    assert "vocal-jax: error:" in capsys.readouterr().err
    assert cli.main(["train", "--set", "train.steps=x", "--out", str(tmp_path / "r")]) == 2
    assert "train.steps expects int" in capsys.readouterr().err


def test_run_folder_of_another_config_is_refused(toy_data, tmp_path):
    from vocal_jax.workdir import RunDirError, prepare_run_dir

    a = config_lib.to_json(tiny_config(toy_data, tmp_path / "c", "train.steps=5"))
    b = config_lib.to_json(tiny_config(toy_data, tmp_path / "c", "train.steps=6"))
    assert prepare_run_dir(tmp_path / "run", a, restart=False) is False
    with pytest.raises(RunDirError, match=r"different config \(train.steps: 5 → 6\).*--restart"):
        prepare_run_dir(tmp_path / "run", b, restart=False)
    assert prepare_run_dir(tmp_path / "run", b, restart=True) is False
