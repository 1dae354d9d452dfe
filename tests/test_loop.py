"""The training run (vocal_jax.loop.train_and_evaluate): exact resume, NaN stop, the logged loss."""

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
import pytest

from tests.conftest import logged_losses, tiny_config
from vocal_jax import DOF_NAMES, loop

REPO = Path(__file__).resolve().parents[1]
# train.steps=12 everywhere here (and in tests/test_predict.py): one compiled step for all.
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


def test_logged_loss_is_rnc_plus_the_configs_lambda_l1(nan_run):
    cfg, _, _, records = nan_run
    weight = cfg.loss.weight
    for r in records:
        for name in DOF_NAMES:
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
    logged = logged_losses(killed)
    assert 4 <= max(logged) < 12, f"the kill did not land mid-run (logged up to step {max(logged)})"
    subprocess.run(cmd + ["--out", str(killed)], check=True, env=env, cwd=REPO, timeout=600)
    straight, resumed = logged_losses(tmp_path / "straight"), logged_losses(killed)
    assert sorted(resumed) == list(range(1, 13))
    assert resumed == straight  # bitwise: the same floats, step by step
