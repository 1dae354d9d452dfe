"""The run folder: its config, orbax checkpoints, metric log and training curves.

``RUN_DIR/config.json``: the resolved config (a run folder belongs to one config);
``RUN_DIR/metrics.jsonl``: one JSON object per logged step (training) or validation;
``RUN_DIR/curves.png``: the training curves, redrawn at every checkpoint;
``RUN_DIR/checkpoints/<step>/``: orbax checkpoints, each holding

- ``state``: parameters, batch statistics, optimizer state, step, PRNG key (a pytree);
- ``loader``: the grain iterator state (JSON), so a resumed run reads the very next batch;
- ``meta``: label statistics, the config, the step (JSON).

Saves are asynchronous and atomic (orbax writes to a temporary folder and renames it when
complete), so a crash never leaves a half checkpoint that looks finished. The last N and the
best by validation loss are kept.

``RUN_DIR/.lock`` is held (``flock``, with the holder's pid in it) by the one ``vocal-jax
train`` that writes the folder; the OS drops it when that process ends, however it ends.
Evaluation only reads and takes no lock. A checkpoint that cannot be restored (deleted or
truncated files) is a :class:`RunDirError` naming the step; a resume falls back to the newest
step that restores and moves the damaged later ones to ``RUN_DIR/checkpoints-damaged/``.
Output folders are checked (:func:`check_output_dir`) before any work: never over input data,
never a file, always writable.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from vocal_jax import DOF_NAMES
from vocal_jax.config import base_config, to_json

BEST_METRIC = "val_loss"
LOCK_FILE = ".lock"
DAMAGED_DIR = "checkpoints-damaged"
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
    # A key the schema gained since that run, at its default, changes nothing the run did.
    defaults = _flatten(json.loads(to_json(base_config())))
    added = {k for k in new.keys() - old.keys() if k in defaults and new[k] == defaults[k]}
    changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k) and k not in added)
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
    tmp = config_path.with_name(f".config.json.tmp{os.getpid()}")
    tmp.write_text(config_json)
    tmp.replace(config_path)
    return (workdir / "checkpoints").is_dir() and any(p.name.isdigit() for p in (workdir / "checkpoints").iterdir())


def make_manager(workdir: str | Path, *, keep: int, read_only: bool = False) -> ocp.CheckpointManager:
    """An orbax manager for ``workdir/checkpoints`` keeping the last ``keep`` and the best."""
    policy = ocp.checkpoint_managers.AnyPreservationPolicy(
        [
            ocp.checkpoint_managers.LatestN(n=keep),
            ocp.checkpoint_managers.BestN(
                get_metric_fn=lambda m: m[BEST_METRIC], reverse=True, n=1, keep_checkpoints_without_metrics=False
            ),
        ]
    )
    options = ocp.CheckpointManagerOptions(
        preservation_policy=None if read_only else policy,
        best_fn=lambda m: m[BEST_METRIC],
        best_mode="min",
        enable_async_checkpointing=not read_only,
        read_only=read_only,
        create=not read_only,
    )
    return ocp.CheckpointManager(Path(workdir).absolute() / "checkpoints", options=options)


def _committed_steps(directory: Path) -> list[int]:
    """Steps whose checkpoint folder has its final name (orbax renames it on commit)."""
    return sorted(int(p.name) for p in Path(directory).iterdir() if p.name.isdigit()) if Path(directory).is_dir() else []


def _save_failed(manager: ocp.CheckpointManager, step: int | str, e: BaseException) -> RunDirError:
    with contextlib.suppress(Exception):
        manager.wait_until_finished()  # an earlier save may still be committing: count it
    good = [s for s in _committed_steps(manager.directory) if s != step]
    last = f"step {good[-1]}" if good else "none"
    return RunDirError(
        f"{manager.directory}: cannot write checkpoint step {step} ({_reason(e)}); training stopped, the last good checkpoint is {last}"
    )


def save(manager: ocp.CheckpointManager, step: int, state: Any, *, loader: dict, meta: dict, metrics: dict | None = None) -> None:
    """Start an asynchronous save of step ``step`` (returns once the arrays are copied).

    Raises:
      RunDirError: the checkpoint folder cannot be written (naming the last good step).
    """
    try:
        manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), loader=ocp.args.JsonSave(loader), meta=ocp.args.JsonSave(meta)),
            metrics=metrics,
            force=True,
        )
    except Exception as e:  # orbax surfaces OS errors as OSError, ValueError or its own types
        raise _save_failed(manager, step, e) from e


def finish(manager: ocp.CheckpointManager, *, quiet: bool = False) -> None:
    """Wait for the last asynchronous save and close the manager; ``quiet`` swallows errors
    (set while another error is on its way up, which this one must not hide).

    Raises:
      RunDirError: the last save failed (naming the last good step), unless ``quiet``.
    """
    try:
        manager.wait_until_finished()
    except Exception as e:
        if not quiet:
            raise _save_failed(manager, manager.latest_step() or "?", e) from e
    finally:
        try:
            manager.close()
        except Exception:
            if not quiet:
                raise


def restore(manager: ocp.CheckpointManager, step: int, abstract_state: Any) -> tuple[Any, dict, dict]:
    """Restore step ``step``: ``(state, loader_state, meta)``; ``abstract_state`` gives shapes and shardings.

    Raises:
      RunDirError: the step cannot be restored (a deleted or truncated file, another model),
        naming the step, the reason, and the steps there are.
    """
    try:
        out = manager.restore(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), loader=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()),
        )
    except Exception as e:  # tensorstore, pytree and JSON errors all mean the same: unusable
        raise RunDirError(
            f"{Path(manager.directory) / str(step)}: checkpoint step {step} cannot be restored ({_reason(e)}); "
            f"steps here: {sorted(manager.all_steps())}"
        ) from e
    return out["state"], out["loader"], out["meta"]


def _warn(message: str) -> None:
    print(f"vocal-jax: warning: {message}", file=sys.stderr, flush=True)


def restore_latest_intact(
    manager: ocp.CheckpointManager, abstract_state: Any, *, set_aside: bool = True, warn: Callable[[str], None] = _warn,
) -> tuple[int, Any, dict, dict] | None:
    """Restore the newest step that restores: ``(step, state, loader_state, meta)``, or None
    when there are no checkpoints.

    Each newer step that fails is reported through ``warn`` (one line: the step and why) and,
    with ``set_aside``, moved to ``RUN_DIR/checkpoints-damaged/`` (kept for a post-mortem, and
    out of the way: the resumed run saves that step again).

    Raises:
      RunDirError: no step restores (naming each one's reason).
    """
    failures: list[tuple[int, RunDirError]] = []
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            state, loader, meta = restore(manager, step, abstract_state)
        except RunDirError as e:
            failures.append((step, e))
            continue
        for bad, error in failures:
            where = f"; moved to {_set_aside(Path(manager.directory), bad)}" if set_aside else ""
            warn(f"checkpoint step {bad} cannot be restored ({_reason(error.__cause__ or error)}){where}; resuming from step {step}")
        if failures and set_aside:
            manager.reload()
        return step, state, loader, meta
    if failures:
        detail = "; ".join(f"step {s}: {_reason(e.__cause__ or e)}" for s, e in failures)
        raise RunDirError(f"{manager.directory}: no checkpoint can be restored ({detail}); use --restart to start over")
    return None


def _set_aside(directory: Path, step: int) -> Path:
    target = directory.parent / DAMAGED_DIR / str(step)
    n = 1
    while target.exists():
        n += 1
        target = directory.parent / DAMAGED_DIR / f"{step}-{n}"
    target.parent.mkdir(parents=True, exist_ok=True)
    (directory / str(step)).rename(target)
    return target


def choose_step(manager: ocp.CheckpointManager, which: str | int = "best") -> int:
    """``"best"`` (lowest validation loss; the latest if none was validated), ``"latest"``, or a step."""
    steps = manager.all_steps()
    if not steps:
        raise RunDirError(f"{manager.directory}: no checkpoints")
    if which == "latest":
        return max(steps)
    if which == "best":
        best = manager.best_step()
        return max(steps) if best is None else best
    step = int(which)
    if step not in steps:
        raise RunDirError(f"{manager.directory}: no checkpoint of step {step} (have {sorted(steps)})")
    return step


def abstract_like(tree: Any) -> Any:
    """Shapes, dtypes and shardings of a pytree of arrays (the restore target)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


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
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            tmp.replace(self.path)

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
