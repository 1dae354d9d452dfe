"""Figures (headless, Agg): training curves, trajectories, latent spaces, predictions, drift.

Every function writes one PNG and returns its path; none opens a window or asks anything.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vocal_jax import DOF_NAMES  # noqa: E402

DPI = 110


def _save(fig: plt.Figure, out: str | os.PathLike) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, out)  # a viewer never sees a half-written figure
    return out


def _read_jsonl(path: str | os.PathLike) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def training_curves(metrics_path: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Loss per head, validation loss, and validation mean |error| against the mean predictor.

    Args:
      metrics_path: a run's ``metrics.jsonl``.
      out: the PNG to write.
    """
    records = _read_jsonl(metrics_path)
    train = [r for r in records if "loss" in r and "loss/x" in r]
    val = [r for r in records if "val_loss" in r]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name in DOF_NAMES:
        steps = [r["step"] for r in train]
        axes[0].plot(steps, [r[f"loss/{name}"] for r in train], label=name, lw=1)
    axes[0].set(title="training loss per head (SupRNC)", xlabel="step", yscale="log")
    axes[0].legend(fontsize=8, ncol=2)
    if val:
        axes[1].plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", color="k")
        for name in DOF_NAMES:
            ratio = [r[f"val/mae/{name}"] / r[f"val/mae_mean/{name}"] if r.get(f"val/mae_mean/{name}") else np.nan for r in val]
            axes[2].plot([r["step"] for r in val], ratio, "o-", label=name, ms=3)
        axes[2].axhline(1.0, color="grey", ls="--", lw=1)
        axes[2].axhline(0.5, color="grey", ls=":", lw=1)
        axes[2].legend(fontsize=8, ncol=2)
    axes[1].set(title="validation loss (sum over heads)", xlabel="step")
    axes[2].set(title="validation |error| / |error| of the mean", xlabel="step", ylim=(0, 1.5))
    return _save(fig, out)
