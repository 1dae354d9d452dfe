"""``vocal-jax sweep``: one training run per value of one axis, each evaluated, then one table.

Three axes (docs/conventions.md §8):

- ``fraction``, the data-scale study (paper Fig. 6): nested fractions of the training pairs;
- ``variety``, the variety study: the first k training drives, each its own world, thinned to
  the pairs of the smallest k, so that the runs differ in variety, not in quantity;
- ``seed``, the seed study: the same data and config with other initial weights and batch
  orders, so that a change is judged against the spread between seeds, not one draw.

Every run is evaluated on the config's test sequences and, with ``clips``, also on the
sequences of another KITTI-layout root (e.g. the real clips): short clips have no 100 m drift
segment, so the table gives their per-pair errors (docs/conventions.md §12). The table
(``sweep.md``), its figures (``sweep.json``) and ``sweep.png`` land in the sweep folder, each
run in ``OUT/<axis>_<value>/``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import ml_collections
import numpy as np

from vocal_jax import DOF_NAMES, atomic
from vocal_jax.report import fmt, jsonable

AXES = {
    "fraction": ("Data-scale study (paper Fig. 6)", "fraction of training pairs"),
    "variety": ("Variety study: distinct training worlds, equal training pairs", "distinct training worlds (the first k drives)"),
    "seed": ("Seed study: the same data and config, other initial weights and batch orders", "seed"),
}
"""Each axis's table title and figure label."""
CLIP_FIGURES = ("forward_error_pct", "speed_ratio", "path_ratio", "heading_deg")
"""The per-pair figures of each extra clip kept in a row (docs/conventions.md §12)."""


class Point(NamedTuple):
    """One run of a sweep: its value on the axis, its folder name, its extra ``--set`` overrides."""

    value: float
    folder: str
    overrides: tuple[str, ...]


class Clips(NamedTuple):
    """Extra sequences every run is also scored on: a KITTI-layout root and sequence names."""

    root: Path
    sequences: tuple[str, ...]


def sweep_points(
    train_sequences: Sequence[str],
    *,
    fractions: Sequence[float] | None = None,
    variety: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
) -> list[Point]:
    """The runs of a sweep, one per value, sorted; a repeated value is one run (two would share a folder).

    Give exactly one of:
      fractions: the data-scale study: nested fractions of the training pairs (``fraction_<f>``).
      variety: the variety study: counts k; run k trains on the first k of
        ``train_sequences`` (the config's, each its own world), thinned to the pairs of the
        smallest k (``variety_<k>``).
      seeds: the seed study: run s sets ``seed=s`` (``seed_<s>``), nothing else.

    Raises:
      ValueError: none or several axes given, a count outside 1 … the number of training
        sequences, or a negative seed.

    >>> sweep_points(["00", "01"], seeds=[1, 0, 1])
    [Point(value=0, folder='seed_0', overrides=('seed=0',)), Point(value=1, folder='seed_1', overrides=('seed=1',))]
    """
    given = [name for name, v in (("--fractions", fractions), ("--variety", variety), ("--seeds", seeds)) if v is not None]
    if len(given) != 1:
        raise ValueError(f"give one of --fractions (the data-scale study), --variety (the variety study) or --seeds (the seed study); got {len(given) or 'none'}"
                         + (f": {' and '.join(given)}" if given else ""))
    if fractions is not None:
        return [Point(f, f"fraction_{f:g}", (f"data.train_fraction={f}",)) for f in sorted(set(fractions))]
    if seeds is not None:
        values = sorted(set(seeds))
        if values[0] < 0:
            raise ValueError(f"--seeds must be whole numbers ≥ 0; got {values}")
        return [Point(s, f"seed_{s}", (f"seed={s}",)) for s in values]
    names = list(train_sequences)
    counts = sorted(set(variety))
    if counts[0] < 1 or counts[-1] > len(names):
        raise ValueError(f"--variety counts must be between 1 and the config's {len(names)} training sequences; got {counts}")
    return [Point(k, f"variety_{k}", (f"data.train_sequences={','.join(names[:k])}", f"data.train_fraction={counts[0] / k}")) for k in counts]


def run_sweep(
    runs: Sequence[tuple[Point, ml_collections.ConfigDict]],
    out: str | Path,
    *,
    axis: str,
    clips: Clips | None = None,
    progress: bool = True,
) -> Path:
    """Train and evaluate each run, then write the table; returns ``OUT/sweep.md``.

    Args:
      runs: each point with its validated, resolved config.
      out: the sweep folder; run ``p`` trains in ``OUT/p.folder``.
      axis: ``"fraction"``, ``"variety"`` or ``"seed"``.
      clips: also score every run on these sequences, into ``OUT/p.folder/eval-clips``.
      progress: progress bars.
    """
    from vocal_jax.evaluate import evaluate_run
    from vocal_jax.loop import train_and_evaluate

    out = Path(out)
    rows: list[tuple[float, dict[str, Any]]] = []
    extra: list[dict[str, Any]] = []
    for point, config in runs:
        run_dir = out / point.folder
        train_and_evaluate(config, run_dir, progress=progress)
        rows.append((point.value, evaluate_run(run_dir, classical=False, progress=progress)))
        if clips is not None:
            res = evaluate_run(run_dir, data_root=clips.root, sequences=list(clips.sequences), out=run_dir / "eval-clips", classical=False, progress=progress)
            extra.append(res["pairs"])
    return write_sweep(out, rows, axis=axis, clips=extra if clips is not None else None)


def write_sweep(out: str | Path, rows: list[tuple[float, dict[str, Any]]], *, axis: str = "fraction", clips: list[dict[str, Any]] | None = None) -> Path:
    """A sweep's table: ``sweep.json``, ``sweep.md`` and ``sweep.png`` (paper Fig. 6 layout).

    Args:
      out: the sweep folder.
      rows: (value on the axis, the run's eval metrics) per run.
      axis: a key of :data:`AXES`; also the key of each row in ``sweep.json``.
      clips: per run, the ``pairs`` figures of its extra clips (``metrics.json``'s ``pairs``:
        sequence → figures); their forward-speed error and speed ratio join the table, and the
        seed study ends with each figure's mean and spread over the seeds.
    """
    from vocal_jax.plots import sweep as sweep_figure

    out = Path(out)
    title, label = AXES[axis]
    table: list[dict[str, Any]] = []
    for k, (value, res) in enumerate(rows):
        spearman = {d: float(np.nanmean([res["ranking"][s][d]["spearman"] for s in res["ranking"]])) for d in DOF_NAMES}
        overall = res["kitti"]["all"]
        row = {axis: value, "spearman": spearman, "t_rel": overall["t_rel"], "r_rel": overall["r_rel"]}
        for group in ("in_family", "out_of_family"):
            if group in res.get("by_world", {}):
                row[f"{group}_t_rel"] = res["by_world"][group]["vocal"]["t_rel"]
        if clips is not None:
            row["clips"] = {s: {f: fig[f] for f in CLIP_FIGURES} for s, fig in clips[k].items() if s != "all"}
        table.append(row)
    atomic.write_text(out / "sweep.json", json.dumps(jsonable(table), indent=2, allow_nan=False))
    atomic.write_text(out / "sweep.md", _markdown(table, axis, title))
    sweep_figure(table, out / "sweep.png", axis=axis, label=label)
    return out / "sweep.md"


def _markdown(table: list[dict[str, Any]], axis: str, title: str) -> str:
    groups = [g for g in ("in_family", "out_of_family") if any(f"{g}_t_rel" in r for r in table)]
    names = sorted({s for r in table for s in r.get("clips", {})})
    cols = ["t_rel", "r_rel", *(f"{g}_t_rel" for g in groups)]
    heads = ["t_rel %", "r_rel deg/100 m", *(f"{g.replace('_', '-')} t_rel %" for g in groups)]
    for s in names:
        cols += [f"{s}/forward_error_pct", f"{s}/speed_ratio"]
        heads += [f"{s} forward-speed error %", f"{s} speed ratio"]

    def cell(r: dict[str, Any], col: str) -> float | None:
        seq, _, fig = col.partition("/")
        return r.get("clips", {}).get(seq, {}).get(fig) if fig else r.get(col)

    digits = {"speed_ratio": 3}
    text = f"# {title}\n\nr_s: mean over the test sequences of the PC-1 Spearman correlation."
    if names:
        text += f" {', '.join(names)}: the extra clips, their per-pair errors (median over pairs)."
    text += "\n\n" + f"| {axis} | " + " | ".join(f"r_s {d}" for d in DOF_NAMES) + " | " + " | ".join(heads) + " |\n"
    text += "|---|" + "---|" * (len(DOF_NAMES) + len(heads)) + "\n"
    for r in table:
        text += f"| {r[axis]:g} | " + " | ".join(fmt(r["spearman"][d], 3) for d in DOF_NAMES) + " | "
        text += " | ".join(fmt(cell(r, c), digits.get(c.partition("/")[2], 2)) for c in cols) + " |\n"
    if axis == "seed" and len(table) > 1:
        spread = []
        for col, head in zip(cols, heads):
            v = np.array([np.nan if cell(r, col) is None else cell(r, col) for r in table], dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                d = digits.get(col.partition("/")[2], 2)
                spread.append(f"{head} {v.mean():.{d}f} (range {v.min():.{d}f}–{v.max():.{d}f})")
        text += f"\nOver the {len(table)} seeds, mean (range): " + "; ".join(spread) + ".\n"
    return text

