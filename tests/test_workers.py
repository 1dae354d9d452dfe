"""The worker pool (vocal_jax.workers), seen through `vocal-jax prepare --workers 2`: its
workers never outlive the command, whether it is killed or asked to stop."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from functools import partial
from pathlib import Path

from tests.conftest import SLOW_CHUNKS
from vocal_jax.workers import WorkerPool

REPO = Path(__file__).resolve().parents[1]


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


def _prepare_with_workers(toy_root: Path, tmp_path: Path, site: str = SLOW_CHUNKS) -> tuple[subprocess.Popen, list[int]]:
    """`vocal-jax prepare --workers 2` on slow chunks (``site``: the sitecustomize that slows
    them); returns it once both workers run."""
    (tmp_path / "sitecustomize.py").write_text(site)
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


def _wait_gone(pids: list[int], seconds: float = 5.0) -> list[int]:
    """The pids still alive after waiting up to ``seconds`` for them to exit."""
    deadline = time.time() + seconds
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def test_workers_exit_when_their_parent_is_killed(toy_root, tmp_path):
    """Fault: `prepare` killed with -9 left its worker processes computing as orphans (parent
    pid 1). Now each worker polls its parent and exits within a second of its death."""
    proc, children = _prepare_with_workers(toy_root, tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not _wait_gone(children), "orphaned workers"


def test_sigterm_stops_the_command_and_its_workers_in_one_line(toy_root, tmp_path):
    """Fault: a plain SIGTERM also orphaned the workers. Now SIGTERM unwinds like Ctrl-C: the pool
    is stopped, one line says so, exit status 130, no worker left."""
    proc, children = _prepare_with_workers(toy_root, tmp_path)
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=10) == 130
    err = proc.stderr.read()
    assert err.strip() == "vocal-jax: interrupted (SIGTERM); stopped", err
    assert not _wait_gone(children), "workers left running"


def test_a_second_sigterm_during_the_clean_up_stops_at_once_in_one_line(toy_root, tmp_path):
    """Fault: a second Ctrl-C or SIGTERM while the first was being handled (the pool stopping,
    a checkpoint finishing) printed a traceback from inside the clean-up. Now the second one
    ends the process at once: status 130 and one line more, no traceback."""
    slow_stop = SLOW_CHUNKS + textwrap.dedent("""
        import vocal_jax.workers as w
        real_stop = w.WorkerPool.stop
        def slow_stop(self):
            time.sleep(30)
            real_stop(self)
        w.WorkerPool.stop = slow_stop
    """)
    proc, children = _prepare_with_workers(toy_root, tmp_path, slow_stop)
    os.kill(proc.pid, signal.SIGTERM)
    time.sleep(1.0)  # into the (slow) stop
    assert proc.poll() is None
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=10) == 130
    err = proc.stderr.read()
    assert err.strip().splitlines() == ["vocal-jax: SIGTERM again; stopped at once"], err
    assert not _wait_gone(children), "workers left running"


def test_started_calls_run_before_their_results_are_asked(tmp_path):
    """`WorkerPool.started` (eval's classical baseline beside the model): every call is on the
    workers at once, before any result is read, and the results come back in submission order;
    with one worker they run here, in order, when asked."""
    src = tmp_path / "src"
    src.write_text("x")
    with WorkerPool(2) as pool:
        results = pool.started([partial(shutil.copyfile, src, tmp_path / f"copy{k}") for k in range(3)])
        deadline = time.time() + 60
        while time.time() < deadline and not all((tmp_path / f"copy{k}").exists() for k in range(3)):
            time.sleep(0.05)
        assert all((tmp_path / f"copy{k}").exists() for k in range(3)), "the calls did not start before their results were asked"
        assert list(results) == [tmp_path / f"copy{k}" for k in range(3)]
    with WorkerPool(1) as pool:
        results = pool.started([partial(shutil.copyfile, src, tmp_path / f"here{k}") for k in range(2)])
        assert not (tmp_path / "here0").exists()  # lazily, in this process
        assert next(results) == tmp_path / "here0" and not (tmp_path / "here1").exists()
        assert list(results) == [tmp_path / "here1"]
