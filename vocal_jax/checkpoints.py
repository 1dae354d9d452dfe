"""Checkpoints: the one contract between training and every reader of a trained model.

``RUN_DIR/checkpoints/<step>/`` holds three items, written by :func:`save` and read by
:func:`restore` (nowhere else):

- ``state``: the :class:`vocal_jax.state.TrainState` pytree (step, stacked parameters,
  batch-norm statistics, optimizer state, base PRNG key);
- ``loader``: the grain iterator's state (JSON), so a resumed run reads the very next batch;
- ``meta``: a :class:`Meta` record (JSON): what prediction needs beside the weights.

Saves are asynchronous and atomic (orbax writes to a temporary folder and renames it when
complete), so a crash never leaves a half checkpoint that looks finished. The last N and the
best by validation loss are kept. A checkpoint that cannot be restored (deleted or truncated
files) is a :class:`CheckpointError` naming the step; :func:`restore_latest_intact` falls back
to the newest step that restores and moves the damaged later ones to
``RUN_DIR/checkpoints-damaged/``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from vocal_jax.data.pipeline import LabelScale
from vocal_jax.flow import Camera

BEST_METRIC = "val_loss"
DAMAGED_DIR = "checkpoints-damaged"


class CheckpointError(RuntimeError):
    """A checkpoint cannot be written or restored, or the one asked for does not exist."""


def _reason(e: BaseException) -> str:
    """An exception as one short line (orbax and tensorstore messages run to kilobytes)."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    text = text if len(text) <= 240 else text[:237] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


@dataclasses.dataclass(frozen=True)
class Meta:
    """What a checkpoint carries beside the weights: everything prediction needs.

    Attributes:
      step: the training step.
      label_mean: (6,) the training split's label mean (docs/conventions.md §5).
      label_std: (6,) its standard deviation; predictions are ``mean + std · output``.
      ranking_mean: (6, D) per head, the mean feature of the training pairs the ranking was
        fitted on (docs/conventions.md §7).
      ranking_direction: (6, D) per head, the first principal direction of those features.
      ranking_pairs: how many training pairs they were fitted on.
      camera: the camera the model is trained for (its full frame: rendered training drives may
        hold only the flow window of it); other cameras' frames are resampled to it.
    """

    step: int
    label_mean: np.ndarray
    label_std: np.ndarray
    ranking_mean: np.ndarray
    ranking_direction: np.ndarray
    ranking_pairs: int
    camera: Camera

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the training camera's frames."""
        return self.camera.width, self.camera.height

    @property
    def labels(self) -> LabelScale:
        """The label standardisation the heads were trained with."""
        return LabelScale(self.label_mean, self.label_std)

    def to_json(self) -> dict[str, Any]:
        """The record as JSON values (arrays as nested lists)."""
        return {
            "step": int(self.step), "label_mean": np.asarray(self.label_mean).tolist(), "label_std": np.asarray(self.label_std).tolist(),
            "ranking": {"mean": np.asarray(self.ranking_mean).tolist(), "direction": np.asarray(self.ranking_direction).tolist(), "pairs": int(self.ranking_pairs)},
            "camera": dataclasses.asdict(self.camera),
        }

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> Meta:
        """The record :meth:`to_json` wrote."""
        ranking = record["ranking"]
        return cls(
            step=int(record["step"]), label_mean=np.asarray(record["label_mean"], np.float64), label_std=np.asarray(record["label_std"], np.float64),
            ranking_mean=np.asarray(ranking["mean"], np.float64), ranking_direction=np.asarray(ranking["direction"], np.float64),
            ranking_pairs=int(ranking["pairs"]), camera=Camera(**record["camera"]),
        )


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


def _save_failed(manager: ocp.CheckpointManager, step: int | str, e: BaseException) -> CheckpointError:
    with contextlib.suppress(Exception):
        manager.wait_until_finished()  # an earlier save may still be committing: count it
    good = [s for s in _committed_steps(manager.directory) if s != step]
    last = f"step {good[-1]}" if good else "none"
    return CheckpointError(
        f"{manager.directory}: cannot write checkpoint step {step} ({_reason(e)}); training stopped, the last good checkpoint is {last}"
    )


def save(manager: ocp.CheckpointManager, step: int, state: Any, *, loader: dict, meta: Meta, metrics: dict | None = None) -> None:
    """Start an asynchronous save of step ``step`` (returns once the arrays are copied).

    Raises:
      CheckpointError: the checkpoint folder cannot be written (naming the last good step).
    """
    try:
        manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), loader=ocp.args.JsonSave(loader), meta=ocp.args.JsonSave(meta.to_json())),
            metrics=metrics,
            force=True,
        )
    except Exception as e:  # orbax surfaces OS errors as OSError, ValueError or its own types
        raise _save_failed(manager, step, e) from e


def finish(manager: ocp.CheckpointManager, *, quiet: bool = False) -> None:
    """Wait for the last asynchronous save and close the manager; ``quiet`` swallows errors
    (set while another error is on its way up, which this one must not hide).

    Raises:
      CheckpointError: the last save failed (naming the last good step), unless ``quiet``.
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


def restore(manager: ocp.CheckpointManager, step: int, abstract_state: Any) -> tuple[Any, dict, Meta]:
    """Restore step ``step``: ``(state, loader_state, meta)``; ``abstract_state`` gives shapes and shardings.

    Raises:
      CheckpointError: the step cannot be restored (a deleted or truncated file, another model),
        naming the step, the reason, and the steps there are.
    """
    previous, held = sys.unraisablehook, []
    sys.unraisablehook = _holding_closed_loop_callbacks(previous, held)
    try:
        out = manager.restore(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), loader=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()),
        )
    except Exception as e:  # tensorstore, pytree and JSON errors all mean the same: unusable
        _drop_closed_loop_callbacks(previous)
        raise CheckpointError(
            f"{Path(manager.directory) / str(step)}: checkpoint step {step} cannot be restored ({_reason(e)}); "
            f"steps here: {sorted(manager.all_steps())}"
        ) from e
    except BaseException:  # Ctrl-C, SIGTERM: not a damaged checkpoint
        _stop_holding(previous, held)
        raise
    _stop_holding(previous, held)
    try:
        meta = Meta.from_json(out["meta"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{Path(manager.directory) / str(step)}: checkpoint step {step} has an unreadable meta record ({_reason(e)})") from e
    return out["state"], out["loader"], meta


_CLOSED_LOOP = "Event loop is closed"


def _is_closed_loop_callback(unraisable: Any) -> bool:
    return unraisable.object is None and isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == _CLOSED_LOOP


def _holding_closed_loop_callbacks(previous: Callable[[Any], None], held: list) -> Callable[[Any], None]:
    """The hook for the time of one restore: "Event loop is closed" callbacks go to ``held``,
    everything else to ``previous``. They start arriving while orbax still unwinds a failure,
    before :func:`restore` sees the exception, so the hold starts before the restore does."""

    def hook(unraisable: Any) -> None:
        if _is_closed_loop_callback(unraisable):
            held.append(unraisable)
            return
        previous(unraisable)

    return hook


def _stop_holding(previous: Callable[[Any], None], held: list) -> None:
    """After a restore that worked: the hook it found again, and what was held passed on to it
    (a restore that worked has no reason to leave such callbacks, so none is hidden)."""
    sys.unraisablehook = previous
    for unraisable in held:
        previous(unraisable)


def _drop_closed_loop_callbacks(previous: Callable[[Any], None]) -> None:
    """Keep a failed restore's leftover reads from printing tracebacks.

    When one array of a restore fails, orbax closes its event loop while tensorstore is still
    completing the other reads; each completion then calls back into the closed loop from
    tensorstore's own thread, and Python reports the ``RuntimeError`` as an unraisable exception:
    hundreds of tracebacks around the one-line error (291 for a tree of 300 arrays). They say
    nothing the :class:`CheckpointError` does not, so exactly those are dropped, for the rest of
    the process (they keep arriving after the error); every other unraisable exception goes to
    ``previous``, the hook that was there before the restore.
    """
    if getattr(previous, "drops_closed_loop_callbacks", False):
        sys.unraisablehook = previous
        return

    def hook(unraisable: Any) -> None:
        if not _is_closed_loop_callback(unraisable):
            previous(unraisable)

    hook.drops_closed_loop_callbacks = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _warn(message: str) -> None:
    print(f"vocal-jax: warning: {message}", file=sys.stderr, flush=True)


def restore_latest_intact(
    manager: ocp.CheckpointManager, abstract_state: Any, *, set_aside: bool = True, warn: Callable[[str], None] = _warn,
) -> tuple[int, Any, dict, Meta] | None:
    """Restore the newest step that restores: ``(step, state, loader_state, meta)``, or None
    when there are no checkpoints.

    Each newer step that fails is reported through ``warn`` (one line: the step and why) and,
    with ``set_aside``, moved to ``RUN_DIR/checkpoints-damaged/`` (kept for a post-mortem, and
    out of the way: the resumed run saves that step again).

    Raises:
      CheckpointError: no step restores (naming each one's reason).
    """
    failures: list[tuple[int, CheckpointError]] = []
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            state, loader, meta = restore(manager, step, abstract_state)
        except CheckpointError as e:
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
        raise CheckpointError(f"{manager.directory}: no checkpoint can be restored ({detail}); use --restart to start over")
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
        raise CheckpointError(f"{manager.directory}: no checkpoints")
    if which == "latest":
        return max(steps)
    if which == "best":
        best = manager.best_step()
        return max(steps) if best is None else best
    step = int(which)
    if step not in steps:
        raise CheckpointError(f"{manager.directory}: no checkpoint of step {step} (have {sorted(steps)})")
    return step


def abstract_like(tree: Any) -> Any:
    """Shapes, dtypes and shardings of a pytree of arrays (the restore target)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


