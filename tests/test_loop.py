"""The training run (vocal_jax.loop.train_and_evaluate): exact resume, NaN stop, the logged loss,
damaged and unwritable checkpoints, and what is refused before any data work."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from tests.conftest import RUN_SETS, SLOW_CHUNKS, TINY_SETS, logged_losses, one_line_error, tiny_config
from vocal_jax import DOF_NAMES, cli, loop
from vocal_jax import config as config_lib
from vocal_jax.checkpoints import CheckpointError
from vocal_jax.workdir import prepare_run_dir

REPO = Path(__file__).resolve().parents[1]
# train.steps=12 everywhere here (and in the session's trained run, tests/conftest.py): one compiled step for all.
SCHEDULE = ("train.steps=12", "train.eval_every=100")


class _Wrapped:
    """A grain iterator seen through ``on_next(count, iterator)`` (counts from 1); state passes through."""

    def __init__(self, it, on_next):
        self.it, self.on_next, self.count = it, on_next, 0

    def __next__(self):
        self.count += 1
        return self.on_next(self.count, self.it)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, s):
        self.it.set_state(s)


def _wrap_iterator(monkeypatch, on_next) -> list[_Wrapped]:
    made, real = [], loop.pipeline.train_iterator

    def make(ds, **kw):
        made.append(_Wrapped(real(ds, **kw), on_next))
        return made[-1]

    monkeypatch.setattr(loop.pipeline, "train_iterator", make)
    return made


def _checkpoints(run: Path) -> list[int]:
    return sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())


@pytest.fixture(scope="module")
def nan_run(toy_data, tmp_path_factory):
    """A run whose 6th batch carries a NaN label: it stops there (checkpoints 2 and 4 kept).

    Returns ``(config, run folder, the NonFiniteError, the steps it logged)``.
    """

    def poison_6(count, it):
        """Feeds a NaN pitch label into the 6th batch."""
        batch = next(it)
        if count == 6:
            batch = dict(batch, label=batch["label"].copy())
            batch["label"][0, 4] = np.nan
        return batch

    base = tmp_path_factory.mktemp("nan")
    cfg = tiny_config(toy_data, base / "cache", *SCHEDULE, "train.checkpoint_every=2")
    with pytest.MonkeyPatch.context() as monkeypatch:
        _wrap_iterator(monkeypatch, poison_6)
        with pytest.raises(loop.NonFiniteError) as stopped:
            loop.train_and_evaluate(cfg, base / "run", progress=False)
    records = [json.loads(line) for line in (base / "run" / "metrics.jsonl").read_text().splitlines()]
    return cfg, base / "run", stopped.value, records


def test_nan_stops_training_and_keeps_the_last_good_checkpoint(nan_run):
    _, run, error, records = nan_run
    assert re.search(r"step 6: non-finite loss or gradient in head\(s\) pitch;.*step 4", str(error)), str(error)
    assert _checkpoints(run) == [2, 4]
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5]  # the NaN step is not logged


def test_logged_loss_is_rnc_plus_each_heads_lambda_l1(nan_run):
    """Each head's logged loss takes its own λ (loss.head_weights, inherited from the default)."""
    cfg, _, _, records = nan_run
    weights = np.broadcast_to(config_lib.loss_weights(cfg), (len(DOF_NAMES),))
    assert len(set(weights.tolist())) > 1
    for r in records:
        for name, weight in zip(DOF_NAMES, weights):
            assert r[f"loss/{name}"] == pytest.approx(r[f"rnc/{name}"] + weight * r[f"l1/{name}"], rel=1e-6, abs=1e-7)
        assert r["loss"] == pytest.approx(sum(r[f"loss/{name}"] for name in DOF_NAMES), rel=1e-6)


def test_resume_restores_the_state_and_the_loader_position(nan_run, tmp_path, monkeypatch):
    """The stopped run's folder as a crash before its step-4 checkpoint leaves it, run again: it
    resumes from step 2 and logs the very floats the first run logged at steps 3 … 5. That needs
    the restored train state AND the restored loader position (a loader started afresh would
    feed batch 1 at step 3); the log lines past step 2 are dropped and written again."""
    cfg, first, _, records = nan_run
    run = tmp_path / "run"
    shutil.copytree(first, run)
    shutil.rmtree(run / "checkpoints" / "4")
    reads = _wrap_iterator(monkeypatch, lambda count, it: next(it))
    loop.train_and_evaluate(cfg, run, progress=False)
    assert reads[0].count == 10, "the resumed run computes steps 3 … 12 only"
    again = logged_losses(run)
    assert sorted(again) == list(range(1, 13))
    before = {r["step"]: [r["loss"]] + [r[f"loss/{n}"] for n in DOF_NAMES] for r in records if "loss/x" in r}
    assert {s: again[s] for s in (1, 2, 3, 4, 5)} == before  # bitwise: the same floats, step by step
    assert _checkpoints(run)[-1] == 12


@pytest.mark.slow
def test_exact_resume_after_kill_9(toy_data, tmp_path):
    sets = [f"data.root={toy_data}", f"data.cache={tmp_path / 'cache'}", "data.synthetic.enabled=False", "data.train_sequences=00,01",
            "data.val_sequences=02", "data.test_sequences=02", "data.crop=96", "model.width=4", "model.stage_sizes=(1, 1)", "model.decoder=(8, 4)",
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
    logged = logged_losses(killed)
    assert 4 <= max(logged) < 12, f"the kill did not land mid-run (logged up to step {max(logged)})"
    subprocess.run(cmd + ["--out", str(killed)], check=True, env=env, cwd=REPO, timeout=600)
    straight, resumed = logged_losses(tmp_path / "straight"), logged_losses(killed)
    assert sorted(resumed) == list(range(1, 13))
    assert resumed == straight  # bitwise: the same floats, step by step


def _logged_metrics(run: Path) -> dict[int, dict]:
    """Per logged step, every logged number but the timings."""
    out: dict[int, dict] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        out.setdefault(record["step"], {}).update({k: v for k, v in record.items() if k not in ("steps_per_s", "samples_per_s")})
    return out


@pytest.fixture(scope="module")
def stopped_run(toy_data, tmp_path_factory) -> tuple[Path, str, list[str], dict[int, dict]]:
    """A tiny 12-step run whose checkpoint folder refuses step 12 (a PermissionError, as orbax
    raises it): ``(run, the error, the checkpoints left, the logged metrics of steps 1–12)``.

    Shared by the two checkpoint faults, so that they cost one training run between them.
    """
    run = tmp_path_factory.mktemp("stopped") / "run"
    real = ocp.CheckpointManager.save

    def failing(self, step, *args, **kwargs):
        if step == 12:
            raise PermissionError(13, "Permission denied", f"{self.directory}/12.orbax-checkpoint-tmp")
        return real(self, step, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ocp.CheckpointManager, "save", failing)
        with pytest.raises(CheckpointError) as info:
            loop.train_and_evaluate(tiny_config(toy_data, run.parent / "cache", *RUN_SETS), run, progress=False)
    return run, str(info.value), sorted(p.name for p in (run / "checkpoints").iterdir()), _logged_metrics(run)


@pytest.mark.slow
def test_a_checkpoint_folder_unwritable_mid_run_stops_naming_the_last_good_step(stopped_run):
    """Fault: a checkpoint folder that became unwritable mid-run raised orbax's PermissionError
    traceback. Now one CheckpointError naming the step and the last good checkpoint, which is kept."""
    _, error, left, _ = stopped_run
    assert error.endswith("training stopped, the last good checkpoint is step 8"), error
    assert "cannot write checkpoint step 12 (PermissionError: " in error and "\n" not in error
    assert left == ["4", "8"]


@pytest.mark.slow
def test_a_damaged_latest_checkpoint_is_set_aside_and_training_resumes_from_the_previous_one(stopped_run, toy_data, capsys):
    """Fault: a damaged latest checkpoint (a truncated data file) blocked resume and eval with
    tensorstore tracebacks. Now `eval --step 8` is one line naming the step, and a resume says
    in one line that step 8 is skipped (moved to checkpoints-damaged/), continues from step 4 and
    ends with exactly the metrics of the uninterrupted run."""
    run, _, _, straight = stopped_run
    assert sorted(straight) == list(range(1, 13))  # the stopped run computed and logged all 12 steps
    for f in (run / "checkpoints" / "8" / "state" / "d").iterdir():
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    assert cli.main(["eval", str(run), "--step", "8", "--no-progress", "--no-classical"]) == 2
    one_line_error(capsys, "checkpoint step 8 cannot be restored")
    loop.train_and_evaluate(tiny_config(toy_data, run.parent / "cache", *RUN_SETS), run, progress=False)
    warning = [line for line in capsys.readouterr().err.splitlines() if "checkpoint step 8" in line]
    assert len(warning) == 1 and "cannot be restored" in warning[0] and "resuming from step 4" in warning[0], warning
    assert (run / "checkpoints-damaged" / "8").is_dir() and (run / "checkpoints" / "12").is_dir()
    assert _logged_metrics(run) == straight


def test_a_run_folder_of_another_config_or_a_file_is_refused_before_any_data_work(tmp_path, capsys):
    """Fault: `train --out RUN_OF_ANOTHER_CONFIG` rendered 843 MB of frames before refusing, and an
    --out that is a file failed only after data prep. Now both are refused first."""
    data, other = tmp_path / "data", tmp_path / "other"
    argv = ["train", "--config", "synthetic:runlocal", "--no-progress", "--set", f"data.root={data}", "--set", f"data.cache={tmp_path / 'cache'}"]
    cfg = config_lib.resolve_paths(config_lib.load_config("synthetic:runlocal"))
    prepare_run_dir(other, config_lib.to_json(cfg), restart=False)
    assert cli.main([*argv, "--out", str(other)]) == 2
    one_line_error(capsys, "holds a run with a different config")
    (tmp_path / "file").write_text("x")
    assert cli.main([*argv, "--out", str(tmp_path / "file")]) == 2
    one_line_error(capsys, "is a file")
    assert not data.exists() and not (tmp_path / "cache").exists()


def test_a_batch_larger_than_the_training_pairs_is_refused_before_the_run_folder_is_claimed(toy_root, tmp_path, capsys):
    """Fault: a batch larger than the training pairs was a ValueError from the pipeline. Now a
    ConfigError naming train.batch_size, before the run folder is claimed."""
    argv = ["train", "--config", "synthetic:runlocal", "--no-progress", "--out", str(tmp_path / "run")]
    for s in (f"data.root={toy_root}", f"data.cache={tmp_path / 'cache'}", *TINY_SETS, *RUN_SETS, "data.val_sequences=01",
              "data.test_sequences=01", "data.prepare_workers=1", "train.batch_size=200"):
        argv += ["--set", s]
    assert cli.main(argv) == 2
    one_line_error(capsys, "train.batch_size = 200 is larger than the 20 training pairs")
    assert not (tmp_path / "run" / "config.json").exists()


def _tiny_programs(tmp_path: Path):
    """The tiny config's step and prediction program, uncompiled, with what they are called on."""
    from vocal_jax import lowering, state
    from vocal_jax.inference import make_predict
    from vocal_jax.parallel import make_mesh
    from vocal_jax.train import make_train_step

    cfg = tiny_config(tmp_path / "data", tmp_path / "cache", *SCHEDULE)
    kernels, mesh = lowering.for_backend(), make_mesh()
    model, _, tx = state.build_model(cfg, kernels)
    window = config_lib.flow_window(cfg)
    step_fn = make_train_step(mesh, model, tx, kernels=kernels, temperature=cfg.loss.temperature, weight=config_lib.loss_weights(cfg),
                              sigma=cfg.loss.augment_sigma)
    predict = make_predict(mesh, model, kernels=kernels)
    return cfg, kernels, mesh, model, tx, window.shape, step_fn, predict


def test_the_programs_compiled_ahead_are_the_ones_the_first_calls_run(tmp_path):
    """The step and the prediction program compiled on the background thread while the data is
    made (loop.CompileAhead) are what the first calls run: no second trace (the step raises
    RetraceError on one) and no compile, nor even a compilation-cache read, at the call."""
    import jax

    from vocal_jax import state
    from vocal_jax.parallel import global_batch

    cfg, kernels, mesh, model, tx, shape, step_fn, predict = _tiny_programs(tmp_path)
    batch, eval_batch = cfg.train.batch_size, cfg.eval.batch_size
    ahead = loop.CompileAhead(step_fn, predict, state.abstract_train_state(model, tx, input_size=shape, mesh=mesh),
                              mesh=mesh, batch_size=batch, eval_batch=eval_batch, input_shape=shape)
    ahead.wait()
    assert not ahead.thread.is_alive()
    train_state = state.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=shape, mesh=mesh,
                                           compiler_options=kernels.init_compiler_options)
    rng = np.random.default_rng(0)
    flow, label = global_batch(mesh, rng.normal(size=(batch, *shape, 2)).astype(np.float32), rng.normal(size=(batch, 6)).astype(np.float32))
    (eval_flow,) = global_batch(mesh, rng.normal(size=(eval_batch, *shape, 2)).astype(np.float32))
    compiles: list[str] = []
    listener = lambda event, seconds, **kw: compiles.append(event) if event == "/jax/core/compile/backend_compile_duration" else None  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        train_state, metrics = step_fn(train_state, flow, label)
        features, _ = predict({"params": train_state.params, "batch_stats": train_state.batch_stats}, eval_flow)
        jax.block_until_ready((metrics, features))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert bool(metrics["finite"]) and features.shape[1] == eval_batch
    assert compiles == []


def test_compile_ahead_hands_the_compilers_error_to_the_run(tmp_path):
    """A program that cannot be compiled (here: a state of the wrong shapes) fails in the run's
    thread, at wait(), with the compiler's own error, not silently on the background thread."""
    import jax

    from vocal_jax import state

    cfg, _, mesh, model, tx, shape, step_fn, predict = _tiny_programs(tmp_path)
    wrong = state.abstract_train_state(model, tx, input_size=(shape[0] * 2, shape[1]), mesh=mesh)
    wrong = wrong.replace(params=jax.tree.map(lambda x: jax.ShapeDtypeStruct((*x.shape, 1), x.dtype, sharding=x.sharding), wrong.params))
    ahead = loop.CompileAhead(step_fn, predict, wrong, mesh=mesh, batch_size=cfg.train.batch_size, eval_batch=cfg.eval.batch_size, input_shape=shape)
    with pytest.raises(Exception) as info:
        ahead.wait()
    assert not isinstance(info.value, loop.NonFiniteError) and str(info.value)
    assert not ahead.thread.is_alive()


def test_a_train_stopped_while_the_step_compiles_exits_at_once(toy_root, tmp_path):
    """`vocal-jax train` compiles its step on a thread while the flow is computed. Stopped then
    (SIGTERM; Ctrl-C alike), it exits at once with the one line and status 130, rather than
    wait for the compiler (made to take a minute here) or abort when the interpreter exits
    under it."""
    (tmp_path / "sitecustomize.py").write_text(SLOW_CHUNKS + textwrap.dedent("""
        if __import__("multiprocessing").parent_process() is None:  # the command, not its flow workers
            import vocal_jax.loop as loop
            real_compile = loop.CompileAhead._compile
            def slow_compile(self, programs):
                time.sleep(60)
                real_compile(self, programs)
            loop.CompileAhead._compile = slow_compile
    """))
    sets = [f"data.root={toy_root}", f"data.cache={tmp_path / 'cache'}", *TINY_SETS, *SCHEDULE, "data.val_sequences=01",
            "data.test_sequences=01", "data.prepare_workers=1"]
    cmd = [sys.executable, "-m", "vocal_jax.cli", "train", "--config", "synthetic:runlocal", "--no-progress", "--out", str(tmp_path / "run")]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO)]))
    proc = subprocess.Popen(cmd + [a for s in sets for a in ("--set", s)], env=env, cwd=REPO, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (tmp_path / "cache").is_dir() and proc.poll() is None:
        time.sleep(0.1)
    time.sleep(2.0)  # into the (slow) flow, with the compile thread started
    assert proc.poll() is None, proc.stderr.read()
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=20) == 130
    err = proc.stderr.read()
    assert err.strip() == "vocal-jax: interrupted (SIGTERM); stopped", err
