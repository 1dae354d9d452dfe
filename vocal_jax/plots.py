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

from vocal_jax import DOF_NAMES, atomic  # noqa: E402
from vocal_jax.metrics import DEVKIT_MIN_SEGMENTS  # noqa: E402

DPI = 110


def _save(fig: plt.Figure, out: str | os.PathLike) -> Path:
    out = Path(out)
    try:
        with atomic.replacing(out, ".png") as tmp:  # a viewer never sees a half-written figure
            fig.savefig(tmp, dpi=DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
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
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), layout="constrained")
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


def trajectory(gt: np.ndarray | None, estimates: dict[str, np.ndarray], out: str | os.PathLike, *, title: str = "") -> Path:
    """Top-down x–z view (camera-0 frame: x right, z forward) of the truth (if any) and the estimates."""
    fig, ax = plt.subplots(figsize=(6, 6))
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="k", lw=2, label="ground truth")
    for name, poses in estimates.items():
        ax.plot(poses[:, 0, 3], poses[:, 2, 3], lw=1.2, label=name)
    start = gt if gt is not None else next(iter(estimates.values()))
    ax.plot([start[0, 0, 3]], [start[0, 2, 3]], "ko", ms=5)
    ax.set(xlabel="x (m)", ylabel="z (m)", title=f"trajectory {title}".strip(), aspect="equal")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out)


def _pca2(x: np.ndarray) -> np.ndarray:
    x = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:2].T if vt.shape[0] >= 2 else np.column_stack([x @ vt[:1].T, np.zeros(len(x))])


def latent_space(features: np.ndarray, values: np.ndarray, out: str | os.PathLike, *, title: str = "") -> Path:
    """Per head, its features' 2-D PCA coloured by the DoF value (the paper's latent figures).

    Args:
      features: (6, n, D) features of n pairs.
      values: (n, 6) the true DoF values.
    """
    fig, axes = plt.subplots(2, 3, figsize=(15, 9), layout="constrained")
    for h, (ax, name) in enumerate(zip(axes.ravel(), DOF_NAMES)):
        xy = _pca2(np.asarray(features[h], np.float64))
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=values[:, h], cmap="viridis", s=6)
        fig.colorbar(sc, ax=ax, label=name)
        ax.set(title=f"{name} head", xlabel="PC 1", ylabel="PC 2")
    fig.suptitle(f"latent space {title} (yellow: large, purple: small)".strip())
    return _save(fig, out)


def predictions(predicted: np.ndarray, truth: np.ndarray, out: str | os.PathLike, *, title: str = "") -> Path:
    """Prediction and truth of each DoF over the frames: (n, 6) each."""
    fig, axes = plt.subplots(6, 1, figsize=(12, 14), sharex=True)
    for h, (ax, name) in enumerate(zip(axes, DOF_NAMES)):
        ax.plot(truth[:, h], color="k", lw=1, label="truth")
        ax.plot(predicted[:, h], lw=0.8, label="prediction")
        ax.set_ylabel(f"{name} ({'m' if h < 3 else 'rad'})")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("pair")
    fig.suptitle(f"predictions {title}".strip())
    return _save(fig, out)


def drift_vs_length(summaries: dict[str, dict], out: str | os.PathLike) -> Path:
    """t_rel and r_rel against segment length, one line per method (from ``per_length``)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for name, summary in summaries.items():
        per = summary.get("per_length", {})
        lengths = sorted(per, key=float)
        xs = [float(k) for k in lengths]
        axes[0].plot(xs, [per[k]["t_rel"] for k in lengths], "o-", label=name)
        axes[1].plot(xs, [per[k]["r_rel"] for k in lengths], "o-", label=name)
    axes[0].set(xlabel="segment length (m)", ylabel="t_rel (%)", title="translation drift")
    axes[1].set(xlabel="segment length (m)", ylabel="r_rel (deg/100 m)", title="rotation drift")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, out)


def drift_vs_speed(summaries: dict[str, dict], out: str | os.PathLike) -> Path:
    """t_rel and r_rel against speed, one line per method (from ``per_speed``), as the devkit plots it.

    x is the bin centre in km/h (m/s × 3.6, the devkit's gnuplot ``$1*3.6``); a bin with fewer
    than 3 segments is left out, as the devkit writes none. y is t_rel in % and r_rel in
    deg/100 m, the units of every other figure here (the devkit's own plot shows deg/m).
    """
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for name, summary in summaries.items():
        per = summary.get("per_speed", {})
        centres = [k for k in sorted(per, key=float) if per[k]["segments"] >= DEVKIT_MIN_SEGMENTS]
        xs = [3.6 * float(k) for k in centres]
        axes[0].plot(xs, [per[k]["t_rel"] for k in centres], "o-", label=name)
        axes[1].plot(xs, [per[k]["r_rel"] for k in centres], "o-", label=name)
    axes[0].set(xlabel="speed (km/h)", ylabel="t_rel (%)", title="translation drift")
    axes[1].set(xlabel="speed (km/h)", ylabel="r_rel (deg/100 m)", title="rotation drift")
    for ax in axes:
        ax.set_ylim(bottom=0)  # the devkit's plots start at 0
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, out)


def sweep(rows: list[dict], out: str | os.PathLike, *, axis: str = "fraction", label: str = "fraction of training pairs") -> Path:
    """The sweep figure: r_s per DoF, and t_rel / r_rel, against the swept value ``rows[i][axis]``."""
    fractions = [r[axis] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for name in DOF_NAMES:
        axes[0].plot(fractions, [r["spearman"][name] for r in rows], "o-", label=name)
    axes[0].set(xlabel=label, ylabel="Spearman r_s", title="feature ranking", ylim=(-0.1, 1.05))
    axes[0].legend(fontsize=8, ncol=2)
    axes[1].plot(fractions, [r["t_rel"] for r in rows], "o-", label="t_rel (%)")
    axes[1].plot(fractions, [r["r_rel"] for r in rows], "s-", label="r_rel (deg/100 m)")
    for key, name in (("in_family_t_rel", "t_rel in-family (%)"), ("out_of_family_t_rel", "t_rel out-of-family (%)")):
        if any(key in r for r in rows):
            axes[1].plot(fractions, [r.get(key, np.nan) for r in rows], "^--", label=name)
    axes[1].set(xlabel=label, title="VO drift")
    axes[1].legend(fontsize=8)
    return _save(fig, out)
