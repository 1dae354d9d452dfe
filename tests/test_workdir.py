"""The run folder (vocal_jax.workdir): one config per folder, one writer at a time, output
folders never over input data, the metric log on resume."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import make_toy_sequence, one_line_error, tiny_config
from vocal_jax import DOF_NAMES, cli
from vocal_jax import config as config_lib
from vocal_jax import workdir
from vocal_jax.workdir import RunDirError, RunLock, prepare_run_dir

REPO = Path(__file__).resolve().parents[1]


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


def test_a_second_train_on_a_locked_run_folder_is_refused_naming_the_holder(tmp_path, capsys):
    """Fault: two `train` on one --out interleaved checkpoints and log lines. Now the first holds
    RUN/.lock (flock, its pid inside); a second writer is refused in one line naming that pid,
    before any work; after kill -9 of the holder the lock is free again (never stale)."""
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom vocal_jax.workdir import RunLock\nRunLock(sys.argv[1]).acquire()\nprint('locked', flush=True)\ntime.sleep(120)", str(run)],
        stdout=subprocess.PIPE, text=True, cwd=REPO,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        argv = ["train", "--config", "synthetic:runlocal", "--no-progress", "--out", str(run),
                "--set", f"data.root={tmp_path / 'data'}", "--set", f"data.cache={tmp_path / 'cache'}"]
        assert cli.main(argv) == 2
        one_line_error(capsys, f"{run}: in use by another `vocal-jax train` (pid {holder.pid})")
        assert not (tmp_path / "data").exists(), "refused before any data was rendered"
    finally:
        holder.kill()
        holder.wait()
    with RunLock(run):  # the kernel dropped the dead holder's lock
        assert (run / ".lock").read_text().strip() == str(os.getpid())


def test_an_output_folder_over_input_data_is_refused_before_anything_is_written(tmp_path, capsys):
    """Fault: `eval RUN --data D --out D` replaced D/poses/02.txt with the prediction. Now an output
    folder that is, contains or lies in a data root's poses/ or sequences/ (or any KITTI root),
    or the --gt-poses folder, is refused before anything is read or written."""
    data = tmp_path / "data"
    make_toy_sequence(data, "02", frames=4)
    truth = (data / "poses" / "02.txt").read_bytes()
    for out in (data, data / "poses", data / "sequences" / "02"):
        assert cli.main(["eval", str(tmp_path / "run"), "--data", str(data), "--out", str(out)]) == 2
        one_line_error(capsys, f"{out}: ", "input data")
    assert cli.main(["eval", str(tmp_path / "run"), "--out", str(data)]) == 2  # any KITTI root, even unnamed
    one_line_error(capsys, "is a KITTI data root")
    (tmp_path / "results").mkdir()
    assert cli.main(["eval", "--results", str(tmp_path / "results"), "--gt-poses", str(data / "poses"), "--out", str(data / "poses")]) == 2
    one_line_error(capsys, "input data")
    assert (data / "poses" / "02.txt").read_bytes() == truth
    assert sorted(p.name for p in (data / "poses").iterdir()) == ["02.txt"]


def test_an_unwritable_run_folder_is_one_line_before_any_data_work(tmp_path, capsys):
    """Fault: a read-only --out raised OSError on config.json (after data prep). Now one line, first."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.access(ro, os.W_OK):  # root ignores permission bits; a kernel file system does not take files
        ro = Path("/proc/vocal-jax-test-run")
    try:
        assert cli.main(["train", "--config", "synthetic:runlocal", "--set", f"data.root={tmp_path / 'data'}", "--out", str(ro / "run")]) == 2
        one_line_error(capsys, "cannot write")
    finally:
        (tmp_path / "ro").chmod(0o755)
    assert not (tmp_path / "data").exists()
