"""The run folder (vocal_jax.workdir): one config per folder, the metric log on resume."""

from __future__ import annotations

import json
import math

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
