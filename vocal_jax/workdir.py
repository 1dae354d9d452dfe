"""The run folder: who writes it, what it belongs to, and where commands may write.

``RUN_DIR/config.json``: the resolved config (a run folder belongs to one config: another is
refused, naming the changed keys, unless ``--restart``); ``RUN_DIR/metrics.jsonl``: one JSON
object per logged step (training) or validation; ``RUN_DIR/curves.png``: the training curves,
redrawn at every checkpoint; ``RUN_DIR/checkpoints/``: :mod:`vocal_jax.checkpoints`'.

``RUN_DIR/.lock`` is held (``flock``, with the holder's pid in it) by the one ``vocal-jax
train`` that writes the folder; the OS drops it when that process ends, however it ends.
Evaluation only reads and takes no lock. Output folders are checked
(:func:`check_output_dir`) before any work: never over input data, never a file, always
writable.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from vocal_jax import DOF_NAMES, atomic
from vocal_jax.checkpoints import DAMAGED_DIR

LOCK_FILE = ".lock"
RUN_FILES = ("checkpoints", DAMAGED_DIR, "metrics.jsonl", "curves.png", "config.json", "eval")


class RunDirError(RuntimeError):
    """A run or output folder cannot be used as asked: another config's run, in use by another
    process, a damaged checkpoint, unwritable, or it would write over input data."""


def _reason(e: BaseException) -> str:
    """An exception as one short line (orbax and tensorstore messages run to kilobytes)."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    text = text if len(text) <= 240 else text[:237] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def check_writable(path: str | os.PathLike) -> None:
    """Refuse a folder (existing or to be created) that is a file or cannot be written.

    Probed with an anonymous temporary file in the nearest existing folder, which leaves
    nothing behind and also catches read-only mounts where permission bits look fine.
    """
    path = Path(path)
    existing = path
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        where = "is a file" if existing == path else f"lies under {existing}, which is a file"
        raise RunDirError(f"{path}: {where}, not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        raise RunDirError(f"{path}: cannot write to {existing} ({e.strerror or _reason(e)})") from None


def check_output_dir(out: str | os.PathLike, *, inputs: Iterable[str | os.PathLike] = (), protected: Iterable[str | os.PathLike] = ()) -> None:
    """Refuse an output folder that would write over input data, is a file, or is unwritable.

    Args:
      out: the folder a command will write (it need not exist yet).
      inputs: KITTI-layout data roots the command reads; the output may not be, contain or
        lie inside their ``poses/`` or ``sequences/``.
      protected: further folders guarded the same way (e.g. ``--gt-poses``).

    Raises:
      RunDirError: naming the folder and what it would overwrite.
    """
    out = Path(out)
    target = out.resolve()
    guarded = [Path(root) / sub for root in inputs for sub in ("poses", "sequences")] + [Path(p) for p in protected]
    for folder in guarded:
        g = folder.resolve()
        if target == g or g in target.parents or target in g.parents:
            raise RunDirError(f"{out}: would write over the input data in {folder}; choose an output folder outside it")
    # Any KITTI root, not only this command's input: OUT/poses/NN.txt would replace its ground truth.
    if (target / "sequences").is_dir() and (target / "poses").is_dir():
        raise RunDirError(f"{out}: is a KITTI data root (it holds sequences/ and poses/); choose another output folder")
    check_writable(out)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _refuse_other_config(workdir: Path, config_json: str) -> None:
    config_path = workdir / "config.json"
    if not config_path.exists():
        return
    try:
        old = _flatten(json.loads(config_path.read_text()))
    except (OSError, ValueError) as e:
        raise RunDirError(f"{config_path}: unreadable ({_reason(e)}); use --restart to discard that run, or another --out folder") from None
    new = _flatten(json.loads(config_json))
    changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    if changed:
        detail = "; ".join(f"{k}: {old.get(k)!r} → {new.get(k)!r}" for k in changed[:8])
        raise RunDirError(
            f"{workdir} holds a run with a different config ({detail}). "
            "Use another --out folder, or --restart to discard that run."
        )


def check_run_dir(workdir: str | os.PathLike, config_json: str, *, restart: bool, inputs: Iterable[str | os.PathLike] = ()) -> None:
    """Everything :func:`prepare_run_dir` would refuse, checked without writing anything.

    Called before any data is rendered or any flow computed, so a wrong ``--out`` costs
    seconds: a file, an unwritable folder, input data, a run of another config.

    Raises:
      RunDirError: naming the folder and the problem.
    """
    workdir = Path(workdir)
    check_output_dir(workdir, inputs=inputs)
    if not restart:
        _refuse_other_config(workdir, config_json)


class RunLock:
    """The exclusive lock of one writer on a run folder: ``flock`` on ``RUN_DIR/.lock``.

    The lock file holds the owner's pid, for the message a second writer gets. The kernel
    drops the lock when the owner's process ends (kill -9 included), so it is never stale.
    A folder that the lock itself created is removed again on release when nothing else
    was written to it.
    """

    def __init__(self, workdir: str | os.PathLike) -> None:
        self.workdir = Path(workdir)
        self._fd: int | None = None
        self._created = False

    def acquire(self) -> RunLock:
        """Take the lock, or raise :class:`RunDirError` naming the pid that holds it."""
        self._created = not self.workdir.exists()
        try:
            self.workdir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.workdir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RunDirError(f"{self.workdir}: cannot create the run folder's lock ({e.strerror or _reason(e)})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirError(
                f"{self.workdir}: in use by another `vocal-jax train` (pid {holder}); "
                "wait for it to finish or stop it, or use another --out folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Drop the lock (and the folder, when the lock made it and it stayed empty)."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):  # leaving an empty folder behind is harmless
            if self._created and [p.name for p in self.workdir.iterdir()] == [LOCK_FILE]:
                (self.workdir / LOCK_FILE).unlink()
                self.workdir.rmdir()
        os.close(self._fd)  # closing the descriptor releases the flock
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def prepare_run_dir(workdir: str | Path, config_json: str, *, restart: bool) -> bool:
    """Claim ``workdir`` for this config (after :func:`check_run_dir`, under :class:`RunLock`).

    Args:
      workdir: the run folder.
      config_json: the resolved config, as :func:`vocal_jax.config.to_json` writes it.
      restart: discard whatever run the folder holds.

    Returns:
      True when the folder holds checkpoints of this config to resume from.

    Raises:
      RunDirError: the folder holds a run of a different config (and ``restart`` is False).
    """
    workdir = Path(workdir)
    config_path = workdir / "config.json"
    if restart:
        for name in RUN_FILES:
            target = workdir / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    _refuse_other_config(workdir, config_json)
    workdir.mkdir(parents=True, exist_ok=True)
    atomic.write_text(config_path, config_json)
    return (workdir / "checkpoints").is_dir() and any(p.name.isdigit() for p in (workdir / "checkpoints").iterdir())


def _json_value(v: Any) -> Any:
    v = float(v)
    return v if np.isfinite(v) else None


class MetricsLog:
    """Appends to ``RUN_DIR/metrics.jsonl`` and redraws ``curves.png`` (only where ``enabled``).

    On a resume from step ``start``, lines of later steps (from the interrupted run) are
    dropped first: those steps are computed again.
    """

    def __init__(self, workdir: str | Path, *, enabled: bool = True, start: int = 0) -> None:
        self.path = Path(workdir) / "metrics.jsonl"
        self.enabled = enabled
        if enabled and self.path.exists():
            lines = [line for line in self.path.read_text().splitlines() if line.strip()]
            kept = [line for line in lines if json.loads(line).get("step", 0) <= start]
            atomic.write_text(self.path, "".join(line + "\n" for line in kept))

    def _write(self, record: dict[str, Any]) -> dict[str, Any]:
        if self.enabled:
            try:
                with open(self.path, "a") as f:
                    f.write(json.dumps(record) + "\n")
            except OSError as e:
                raise RunDirError(f"{self.path}: cannot write the log ({e.strerror or _reason(e)}); training stopped") from None
        return record

    def train(self, step: int, m: dict[str, np.ndarray], *, rate: float | None, batch_size: int, lr: float) -> dict[str, Any]:
        """Log one training step's metrics (per head: loss, rnc, l1, gradient norm)."""
        record: dict[str, Any] = {"step": step, "loss": _json_value(m["loss"]), "lr": lr}
        for h, name in enumerate(DOF_NAMES):
            for key, source in (("loss", "head_loss"), ("rnc", "rnc"), ("l1", "l1"), ("grad_norm", "grad_norm")):
                record[f"{key}/{name}"] = _json_value(m[source][h])
        if rate:
            record["steps_per_s"], record["samples_per_s"] = rate, rate * batch_size
        return self._write(record)

    def validation(self, step: int, scores: dict[str, float]) -> dict[str, Any]:
        """Log one validation."""
        return self._write({"step": step, **{k: _json_value(v) for k, v in scores.items()}})

    def plot(self) -> None:
        """Redraw the training curves next to the log."""
        if self.enabled and self.path.exists():
            from vocal_jax.plots import training_curves

            try:
                training_curves(self.path, self.path.with_name("curves.png"))
            except OSError as e:
                raise RunDirError(f"{self.path.with_name('curves.png')}: cannot write ({e.strerror or _reason(e)}); training stopped") from None
