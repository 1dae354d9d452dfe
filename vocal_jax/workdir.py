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
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from vocal_jax import DOF_NAMES

BEST_METRIC = "val_loss"


class RunDirError(RuntimeError):
    """The run folder cannot be used as asked (e.g. it holds a run of another config)."""


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def prepare_run_dir(workdir: str | Path, config_json: str, *, restart: bool) -> bool:
    """Claim ``workdir`` for this config.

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
        for name in ("checkpoints", "metrics.jsonl", "curves.png", "config.json", "eval"):
            target = workdir / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    if config_path.exists():
        old, new = _flatten(json.loads(config_path.read_text())), _flatten(json.loads(config_json))
        changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
        if changed:
            detail = "; ".join(f"{k}: {old.get(k)!r} → {new.get(k)!r}" for k in changed[:8])
            raise RunDirError(
                f"{workdir} holds a run with a different config ({detail}). "
                "Use another --out folder, or --restart to discard that run."
            )
    workdir.mkdir(parents=True, exist_ok=True)
    config_path.write_text(config_json)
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


def save(manager: ocp.CheckpointManager, step: int, state: Any, *, loader: dict, meta: dict, metrics: dict | None = None) -> None:
    """Start an asynchronous save of step ``step`` (returns once the arrays are copied)."""
    manager.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), loader=ocp.args.JsonSave(loader), meta=ocp.args.JsonSave(meta)),
        metrics=metrics,
        force=True,
    )


def restore(manager: ocp.CheckpointManager, step: int, abstract_state: Any) -> tuple[Any, dict, dict]:
    """Restore step ``step``: ``(state, loader_state, meta)``; ``abstract_state`` gives shapes and shardings."""
    out = manager.restore(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), loader=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()),
    )
    return out["state"], out["loader"], out["meta"]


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
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")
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

            training_curves(self.path, self.path.with_name("curves.png"))
