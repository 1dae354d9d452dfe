"""The faults the project survives (issue 12): nothing lost, nothing overwritten, no traceback.

One test per fault, in the issue's order; each docstring says the fault and what happens now.
Expected problems end with one line ``vocal-jax: error: …`` and exit status 2.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from tests.conftest import TINY_SETS, make_toy_sequence
from tests.conftest import tiny_config as conftest_tiny_config
from vocal_jax import cli, loop
from vocal_jax import config as config_lib
from vocal_jax.data import cache, kitti
from vocal_jax.synth.dataset import RenderOptions, ensure_rendered
from vocal_jax.flow import FlowWindow
from vocal_jax.workdir import RunDirError, RunLock, prepare_run_dir

REPO = Path(__file__).resolve().parents[1]
SMALL = FlowWindow("crop_resize", crop=96, size=32)
# The tiny training run of tests/conftest.py at 12 steps (the programs of tests/test_loop.py,
# so the session's compilation cache serves all of them).
RUN_SETS = ("train.steps=12", "train.checkpoint_every=4", "train.eval_every=100")
FAULT_SETS = (*TINY_SETS, *RUN_SETS)


def tiny_config(root: Path, cache_dir: Path, *extra: str):
    return conftest_tiny_config(root, cache_dir, *RUN_SETS, *extra)


def one_line_error(capsys, *fragments: str) -> str:
    """The command's stderr: exactly one ``vocal-jax: error:`` line holding every fragment."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("vocal-jax: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def _children(pid: int) -> list[int]:
    """Live (not zombie) child processes of ``pid``, read from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                state, ppid = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:2]
            except (OSError, ValueError):
                continue
            if int(ppid) == pid and state != "Z":
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
# Data loss and corruption.


def test_1_second_train_on_one_run_folder_is_refused_naming_the_holder(tmp_path, capsys):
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


def test_2_eval_never_writes_over_input_data(tmp_path, capsys):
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


def test_3_synth_refuses_to_replace_a_sequence(tmp_path, capsys):
    """Fault: `synth --out ROOT` silently replaced an existing sequence (30 frames became 10). Now
    it is refused unless --overwrite; the project's own cache (ensure_rendered) still re-renders an
    incomplete synthetic sequence."""
    root = tmp_path / "root"
    synth = ["synth", "--out", str(root), "--size", "96x32", "--no-progress"]
    assert cli.main([*synth, "--frames", "3"]) == 0
    capsys.readouterr()
    assert cli.main([*synth, "--frames", "2"]) == 2
    one_line_error(capsys, "sequence 00 exists already", "--overwrite")
    assert len(kitti.open_sequence(root, "00")) == 3
    assert cli.main([*synth, "--frames", "2", "--overwrite"]) == 0
    assert len(kitti.open_sequence(root, "00")) == 2
    options = RenderOptions(frames=3, size=(96, 32), seed=0)
    ensure_rendered(root, ["00"], options, progress=False)
    assert len(kitti.open_sequence(root, "00")) == 3
    # A render killed before its last frame leaves its record marked incomplete: drawn again.
    record = root / "sequences" / "00" / "world.json"
    made = json.loads(record.read_text())
    assert made["complete"] is True
    record.write_text(json.dumps({**made, "complete": False}))
    ensure_rendered(root, ["00"], options, progress=False)
    assert json.loads(record.read_text())["complete"] is True
    # A sequence of another world family than the config asks is drawn again, in that family.
    parking = RenderOptions(frames=3, size=(96, 32), seed=0, worlds={"00": "parking"})
    ensure_rendered(root, ["00"], parking, progress=False)
    assert json.loads(record.read_text())["family"] == "parking"


# ---------------------------------------------------------------------------------------------
# Recovery.


def _losses(run: Path) -> dict[int, dict]:
    """Per logged step, every logged number but the timings."""
    out = {}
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
        with pytest.raises(RunDirError) as info:
            loop.train_and_evaluate(tiny_config(toy_data, run.parent / "cache"), run, progress=False)
    return run, str(info.value), sorted(p.name for p in (run / "checkpoints").iterdir()), _losses(run)


@pytest.mark.slow
def test_4_damaged_latest_checkpoint_resumes_from_the_previous_step(stopped_run, toy_data, capsys):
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
    loop.train_and_evaluate(tiny_config(toy_data, run.parent / "cache"), run, progress=False)
    warning = [line for line in capsys.readouterr().err.splitlines() if "checkpoint step 8" in line]
    assert len(warning) == 1 and "cannot be restored" in warning[0] and "resuming from step 4" in warning[0], warning
    assert (run / "checkpoints-damaged" / "8").is_dir() and (run / "checkpoints" / "12").is_dir()
    assert _losses(run) == straight


def test_5_truncated_flow_cache_is_recomputed(toy_root, tmp_path):
    """Fault: a truncated flows.npy was reported `cached` and training died in numpy (mmap length
    is greater than file size). Now the manifest records the arrays' sizes: loading says
    CacheError naming the file, and prepare computes the damaged sequence again."""
    out = tmp_path / "cache"
    cache.prepare(toy_root, out, ["00", "01"], spec=SMALL, progress=False)
    good = np.array(cache.load_sequence(out, "00")[0])
    flows = out / "00" / "flows.npy"
    flows.write_bytes(flows.read_bytes()[:-1000])
    with pytest.raises(cache.CacheError, match=r"00/flows\.npy has \d+ bytes, the manifest records \d+"):
        cache.load_sequence(out, "00")
    assert cache.prepare(toy_root, out, ["00", "01"], spec=SMALL, progress=False) == {"00": "computed", "01": "cached"}
    np.testing.assert_array_equal(cache.load_sequence(out, "00")[0], good)


# A flow chunk that takes a minute, in the workers too (spawned: they import sitecustomize).
_SLOW_CHUNKS = """
import time
import vocal_jax.data.cache as c
real = c._compute_chunk
def slow(*a):
    time.sleep(60)
    return real(*a)
c._compute_chunk = slow
"""


def _prepare_with_workers(toy_root: Path, tmp_path: Path) -> tuple[subprocess.Popen, list[int]]:
    """`vocal-jax prepare --workers 2` on slow chunks; returns it once both workers run."""
    (tmp_path / "sitecustomize.py").write_text(_SLOW_CHUNKS)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO)]))
    cmd = [sys.executable, "-m", "vocal_jax.cli", "prepare", "--data", str(toy_root), "--cache", str(tmp_path / "cache"),
           "--workers", "2", "--crop", "96", "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    workers: list[int] = []
    while time.time() < deadline and len(workers) < 2 and proc.poll() is None:
        workers = [p for p in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
        time.sleep(0.1)
    assert len(workers) == 2, "the flow workers did not start"
    time.sleep(1.0)  # into their (slow) chunks
    return proc, _children(proc.pid)


def test_6_flow_workers_exit_when_prepare_is_killed(toy_root, tmp_path):
    """Fault: `prepare` killed with -9 left its worker processes computing as orphans (parent
    pid 1). Now each worker polls its parent and exits within a second of its death."""
    proc, children = _prepare_with_workers(toy_root, tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(p) for p in children):
        time.sleep(0.1)
    assert not [p for p in children if _alive(p)], "orphaned workers"


def test_6_sigterm_stops_prepare_and_its_workers(toy_root, tmp_path):
    """Fault: a plain SIGTERM also orphaned the workers. Now SIGTERM unwinds like Ctrl-C: the pool
    is stopped, one line says so, exit status 130, no worker left."""
    proc, children = _prepare_with_workers(toy_root, tmp_path)
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=10) == 130
    err = proc.stderr.read()
    assert err.strip() == "vocal-jax: interrupted (SIGTERM); stopped", err
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(p) for p in children):
        time.sleep(0.1)
    assert not [p for p in children if _alive(p)]


def test_7_run_folder_is_checked_before_any_data_work(tmp_path, capsys):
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


# ---------------------------------------------------------------------------------------------
# One-line errors instead of tracebacks.


def test_8_crop_larger_than_the_frames(toy_root, tmp_path, capsys):
    """Fault: the default 224 crop on 240×120 frames failed at flow time with a traceback. Now
    prepare checks the window against the first frame before any flow, naming both sizes."""
    assert cli.main(["prepare", "--data", str(toy_root), "--cache", str(tmp_path / "c"), "--workers", "1"]) == 2
    one_line_error(capsys, "000000.png: frames are 240×120", "224×224 flow window")
    assert not (tmp_path / "c").exists()


def test_8_read_only_out(tmp_path, capsys):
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


def test_8_batch_larger_than_the_training_pairs(toy_root, tmp_path, capsys):
    """Fault: a batch larger than the training pairs was a ValueError from the pipeline. Now a
    ConfigError naming train.batch_size, before the run folder is claimed."""
    argv = ["train", "--config", "synthetic:runlocal", "--no-progress", "--out", str(tmp_path / "run")]
    for s in (f"data.root={toy_root}", f"data.cache={tmp_path / 'cache'}", *FAULT_SETS, "data.val_sequences=01",
              "data.test_sequences=01", "data.prepare_workers=1", "train.batch_size=200"):
        argv += ["--set", s]
    assert cli.main(argv) == 2
    one_line_error(capsys, "train.batch_size = 200 is larger than the 20 training pairs")
    assert not (tmp_path / "run" / "config.json").exists()


def test_8_zero_temperature(tmp_path, capsys):
    """Fault: loss.temperature=0.0 ended in a JAX traceback. Now validation refuses it."""
    assert cli.main(["train", "--set", "loss.temperature=0.0", "--out", str(tmp_path / "run")]) == 2
    one_line_error(capsys, "loss.temperature must be > 0")


def test_8_eval_step_that_is_not_a_number(tmp_path, capsys):
    """`eval --step abc` is an argparse usage error (exit 2), not a traceback."""
    assert cli.main(["eval", str(tmp_path), "--step", "abc"]) == 2
    err = capsys.readouterr().err
    assert "expected best, latest or a step number; got 'abc'" in err and "Traceback" not in err


@pytest.mark.slow
def test_8_unwritable_checkpoint_folder_mid_run(stopped_run):
    """Fault: a checkpoint folder that became unwritable mid-run raised orbax's PermissionError
    traceback. Now one RunDirError naming the step and the last good checkpoint, which is kept."""
    _, error, left, _ = stopped_run
    assert error.endswith("training stopped, the last good checkpoint is step 8"), error
    assert "cannot write checkpoint step 12 (PermissionError: " in error and "\n" not in error
    assert left == ["4", "8"]


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.steps=True", "train.steps expects int, got 'True'"),
        ("seed=False", "seed expects int, got 'False'"),
        ("train.learning_rate=1e400", "train.learning_rate expects a finite number"),
        ("loss.temperature=-1.0", "loss.temperature must be > 0"),
        ("loss.weight=-2", "loss.weight must be ≥ 0"),
        ("data.val_sequences=1.5", "write --set data.val_sequences=00,02 or --set 'data.val_sequences=[\"00\", \"02\"]'"),
    ],
)
def test_9_nonsense_values_are_refused(override, message, tmp_path, capsys):
    """Fault: bools for ints (bool is an int in Python), an infinite learning rate and a negative
    temperature were accepted. Now each is one line naming the key (and what to write)."""
    assert cli.main(["train", "--set", override, "--out", str(tmp_path / "run")]) == 2
    one_line_error(capsys, message)


def test_9_a_number_for_a_sequence_list_is_its_name():
    """`data.val_sequences=10` said `expects a sequence of str, got (10,)`; digits are now the name."""
    cfg = config_lib.load_config("synthetic")
    config_lib.apply_overrides(cfg, ["data.val_sequences=10", "data.train_sequences=10,11"])
    assert cfg.data.val_sequences == ("10",) and cfg.data.train_sequences == ("10", "11")


def test_10_overflowing_pose_is_refused_with_its_line(tmp_path, capsys):
    """Fault: a translation of 1e308 made `eval --results` spin for minutes in the ATE alignment.
    Now read_poses refuses |value| > 1e12 naming the file and line, in well under a second."""
    gt, results = tmp_path / "gt", tmp_path / "results"
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 2, 3] = np.arange(20.0)
    kitti.write_poses(gt / "09.txt", poses)
    lines = (gt / "09.txt").read_text().splitlines()
    lines[2] = " ".join(["1", "0", "0", "1e308", "0", "1", "0", "0", "0", "0", "1", "0"])
    (results / "09.txt").parent.mkdir()
    (results / "09.txt").write_text("\n".join(lines) + "\n")
    start = time.time()
    assert cli.main(["eval", "--results", str(results), "--gt-poses", str(gt)]) == 2
    one_line_error(capsys, "results/09.txt:3: value 1e+308 is out of range")
    assert time.time() - start < 10


def test_11_builtin_config_names_win_over_paths(tmp_path, monkeypatch):
    """Fault: after `synth --out synthetic`, a plain `train` said `synthetic: config file not found`
    (a folder `kitti` broke kitti:runlocal; a file `synthetic` gave an AttributeError). Now a
    built-in name wins unless the argument ends in .py or holds a path separator."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "synthetic" / "sequences").mkdir(parents=True)
    (tmp_path / "kitti").mkdir()
    assert config_lib.load_config(None).data.synthetic.enabled
    assert config_lib.load_config("kitti:runlocal").data.root == ""
    (tmp_path / "other").mkdir()
    monkeypatch.chdir(tmp_path / "other")
    Path("synthetic").write_text("from vocal_jax.configs.kitti import get_config\n")
    assert config_lib.load_config("synthetic").data.synthetic.enabled, "the built-in, not the file"
    assert not config_lib.load_config("./synthetic").data.synthetic.enabled, "./ names the file"


def test_12_missing_results_folder_is_named(tmp_path, capsys):
    """Fault: a missing --results/--gt-poses said "no NN.txt with a matching ground-truth file".
    Now it says which folder does not exist."""
    (tmp_path / "gt").mkdir()
    assert cli.main(["eval", "--results", str(tmp_path / "nowhere"), "--gt-poses", str(tmp_path / "gt")]) == 2
    one_line_error(capsys, "nowhere: --results folder not found")
    assert cli.main(["eval", "--results", str(tmp_path / "gt"), "--gt-poses", str(tmp_path / "none")]) == 2
    one_line_error(capsys, "none: --gt-poses folder not found")
