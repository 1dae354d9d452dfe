"""The run folder (vocal_jax.workdir): one config per folder, the metric log on resume, orbax checkpoints."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import tiny_config
from vocal_jax import DOF_NAMES
from vocal_jax import config as config_lib
from vocal_jax import workdir
from vocal_jax.workdir import RunDirError, prepare_run_dir


def test_run_folder_of_another_config_is_refused(tmp_path):
    a = config_lib.to_json(tiny_config(tmp_path / "data", tmp_path / "c", "train.steps=5"))
    b = config_lib.to_json(tiny_config(tmp_path / "data", tmp_path / "c", "train.steps=6"))
    assert prepare_run_dir(tmp_path / "run", a, restart=False) is False
    with pytest.raises(RunDirError, match=r"different config \(train.steps: 5 → 6\).*--restart"):
        prepare_run_dir(tmp_path / "run", b, restart=False)
    assert prepare_run_dir(tmp_path / "run", b, restart=True) is False


def _step_metrics(loss: float) -> dict[str, np.ndarray]:
    heads = np.arange(6, dtype=np.float32)
    return {"loss": np.float32(loss), "head_loss": heads + loss, "rnc": heads, "l1": heads / 2, "grad_norm": heads * 3}


def test_metrics_log_drops_the_steps_after_the_resumed_one(tmp_path):
    path = tmp_path / "metrics.jsonl"
    lines = [{"step": s, "loss": float(s)} for s in range(1, 7)] + [{"step": 4, "val_loss": 0.5}, {"step": 6, "val_loss": 0.4}]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    workdir.MetricsLog(tmp_path, enabled=False, start=2)  # a non-primary process leaves the file alone
    assert path.read_text().count("\n") == len(lines)
    log = workdir.MetricsLog(tmp_path, start=4)
    kept = [json.loads(line) for line in path.read_text().splitlines()]
    assert kept == [r for r in lines if r["step"] <= 4]
    record = log.train(5, _step_metrics(float("nan")), rate=2.0, batch_size=8, lr=1e-3)
    log.validation(5, {"val_loss": np.float64(0.25), "val/spearman/z": math.nan})
    written = [json.loads(line) for line in path.read_text().splitlines()][len(kept):]
    assert written[0] == record and record["loss"] is None  # non-finite values are null
    assert record["steps_per_s"] == 2.0 and record["samples_per_s"] == 16.0
    assert [record[f"grad_norm/{n}"] for n in DOF_NAMES] == [0.0, 3.0, 6.0, 9.0, 12.0, 15.0]
    assert written[1] == {"step": 5, "val_loss": 0.25, "val/spearman/z": None}


def _tree(step: int) -> dict:
    return {"w": jnp.full((2, 3), float(step), jnp.float32), "n": jnp.asarray(step, jnp.int32)}


def test_checkpoints_choose_and_restore(tmp_path):
    manager = workdir.make_manager(tmp_path, keep=2)
    with pytest.raises(RunDirError, match="no checkpoints"):
        workdir.choose_step(manager, "best")
    for step, val_loss in ((2, 0.5), (4, 0.2), (6, None), (8, 0.9)):
        workdir.save(manager, step, _tree(step), loader={"position": step}, meta={"step": step},
                     metrics=None if val_loss is None else {workdir.BEST_METRIC: val_loss})
    manager.wait_until_finished()
    # The last 2 and the best by validation loss are kept.
    assert sorted(manager.all_steps()) == [4, 6, 8]
    assert workdir.choose_step(manager, "best") == 4
    assert workdir.choose_step(manager, "latest") == 8
    assert workdir.choose_step(manager, "6") == workdir.choose_step(manager, 6) == 6
    with pytest.raises(RunDirError, match=r"no checkpoint of step 2 \(have \[4, 6, 8\]\)"):
        workdir.choose_step(manager, 2)
    state, loader, meta = workdir.restore(manager, 6, workdir.abstract_like(_tree(0)))
    np.testing.assert_array_equal(state["w"], np.full((2, 3), 6.0))
    assert int(state["n"]) == 6 and state["w"].dtype == jnp.float32
    assert loader == {"position": 6} and meta == {"step": 6}
    manager.close()
    # Evaluation's read-only view of the same folder.
    reader = workdir.make_manager(tmp_path, keep=1, read_only=True)
    assert workdir.choose_step(reader, "best") == 4 and sorted(reader.all_steps()) == [4, 6, 8]
    reader.close()


def test_best_without_any_validation_is_the_latest(tmp_path):
    manager = workdir.make_manager(tmp_path, keep=3)
    for step in (3, 6):
        workdir.save(manager, step, _tree(step), loader={}, meta={})
    manager.wait_until_finished()
    assert workdir.choose_step(manager, "best") == 6
    manager.close()
    assert prepare_run_dir(tmp_path, "{}", restart=False) is True  # checkpoints of this config: resume
