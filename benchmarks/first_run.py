"""The README's main job as a new user has it: from an empty cache to the report, stage by stage.

Runs ``vocal-jax train --out RUN && vocal-jax eval RUN`` (the built-in default, or
``--config``) in a fresh cache folder (``XDG_CACHE_HOME`` set to a new temporary folder, so
nothing rendered, cached or compiled before is reused), as two subprocesses, and times:

- ``render``: from the start until the last sequence's ``world.json`` says it is complete;
- ``flow``: until the last flow-cache ``manifest.json`` is written (rendering and flow may
  overlap: both are times since the start);
- ``train``: until ``vocal-jax train`` exits (compiling and the training steps);
- ``eval``: ``vocal-jax eval``, its own wall time;

each read from the files the stage writes, so the command runs exactly as a user runs it.
``--reference PYTHON`` also runs the same job with another checkout's interpreter (e.g. one
whose package computes flow on the whole frame), one after the other in the same run, so the
two are compared on the same machine under the same load. It must be the Python of that
checkout's own environment (its own ``pip install -e``): the editable install maps
``vocal_jax.configs`` to its checkout's ``configs/``, so an interpreter pointed at another
checkout by ``PYTHONPATH`` alone still reads this checkout's configs. ``--reference-first`` runs
the reference before this checkout: the machine's speed can drift by a fifth within minutes, so
a pair is best measured in both orders. The drift of each run on its test drives comes from its
``eval/metrics.json``.

Example::

    python benchmarks/first_run.py --json benchmarks/results/first_run.json
    python benchmarks/first_run.py --reference /path/to/old/checkout/.venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from benchmarks import harness  # noqa: E402


def _latest_mtime(paths: list[Path]) -> float | None:
    times = [p.stat().st_mtime for p in paths if p.is_file()]
    return max(times) if times else None


def _complete_renders(data: Path) -> list[Path]:
    out = []
    for record in data.glob("sequences/*/world.json"):
        try:
            if json.loads(record.read_text()).get("complete"):
                out.append(record)
        except (OSError, ValueError):
            continue
    return out


def first_run(python: str, config: str | None, work: Path) -> dict[str, Any]:
    """One main job with ``python``'s vocal-jax, in a fresh cache under ``work``."""
    cache, run = work / "cache", work / "run"
    env = {**os.environ, "XDG_CACHE_HOME": str(cache), "JAX_COMPILATION_CACHE_DIR": str(cache / "xla")}
    cli = [python, "-m", "vocal_jax.cli"]
    options = (["--config", config] if config else []) + ["--no-progress"]
    start = time.time()
    subprocess.run([*cli, "train", "--out", str(run), *options], env=env, check=True, stdout=subprocess.DEVNULL)
    trained = time.time()
    subprocess.run([*cli, "eval", str(run), "--no-progress"], env=env, check=True, stdout=subprocess.DEVNULL)
    done = time.time()
    data = next(cache.glob("vocal-jax/*/data"))
    rendered = _latest_mtime(_complete_renders(data))
    flowed = _latest_mtime(list(cache.glob("vocal-jax/*/flow/*/manifest.json")))
    results = json.loads((run / "eval" / "metrics.json").read_text())
    by_world = results.get("by_world", {})
    return {
        "python": python,
        "seconds": {
            "render_done": None if rendered is None else rendered - start,
            "flow_done": None if flowed is None else flowed - start,
            "train_done": trained - start,
            "eval": done - trained,
            "total": done - start,
        },
        "drift": {
            "all": results["kitti"]["all"],
            "in_family": by_world.get("in_family", {}).get("vocal"),
            "out_of_family": by_world.get("out_of_family", {}).get("vocal"),
            "classical_all": results.get("baselines", {}).get("classical", {}).get("kitti", {}).get("all"),
        },
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    machine = harness.machine_info()  # before the work loads the machine
    runs = {}
    order = (("this", sys.executable), ("reference", args.reference))
    for name, python in reversed(order) if args.reference_first else order:
        if python is None:
            continue
        work = Path(tempfile.mkdtemp(prefix=f"vocal-jax-first-run-{name}-"))
        try:
            runs[name] = first_run(python, args.config, work)
        finally:
            if not args.keep:
                shutil.rmtree(work, ignore_errors=True)
    return {"config": args.config or "synthetic (the default)", "runs": runs, "machine": machine}


def report(payload: dict[str, Any]) -> str:
    columns = [(key, key, fmt) for key, fmt in (
        ("run", "s"), ("render done s", ".0f"), ("flow done s", ".0f"), ("train done s", ".0f"), ("eval s", ".0f"),
        ("total s", ".0f"), ("t_rel %", ".2f"), ("r_rel deg/100m", ".2f"), ("in-family t_rel", ".2f"), ("out-of-family t_rel", ".2f"),
    )]
    rows = []
    for name, r in payload["runs"].items():
        s, d = r["seconds"], r["drift"]
        rows.append({
            "run": name, "render done s": s["render_done"], "flow done s": s["flow_done"], "train done s": s["train_done"],
            "eval s": s["eval"], "total s": s["total"], "t_rel %": d["all"]["t_rel"], "r_rel deg/100m": d["all"]["r_rel"],
            "in-family t_rel": (d["in_family"] or {}).get("t_rel"), "out-of-family t_rel": (d["out_of_family"] or {}).get("t_rel"),
        })
    text = f"first run of {payload['config']} on {payload['machine'].get('cpu', '?')}\n" + harness.format_table(rows, columns)
    if {"this", "reference"} <= payload["runs"].keys():
        ratio = payload["runs"]["reference"]["seconds"]["total"] / payload["runs"]["this"]["seconds"]["total"]
        text += f"\nreference ÷ this (total wall time): {ratio:.2f}×"
    return text


def options() -> argparse.ArgumentParser:
    p = harness.parser(__doc__)
    p.add_argument("--config", default=None, help="config name or file (default: the built-in default)")
    p.add_argument("--reference", default=None, help="the Python interpreter of another checkout to run the same job with")
    p.add_argument("--reference-first", action="store_true",
                   help="run the reference job before this one (the machine's speed drifts: a second run in the other order tells it from the change)")
    p.add_argument("--keep", action="store_true", help="keep the temporary run and cache folders")
    return p


if __name__ == "__main__":
    harness.main(options(), run, report)
