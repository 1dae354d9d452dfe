"""The shared benchmark harness: timing, peak memory, machine facts, tables and JSON.

Every benchmark in ``benchmarks/`` times with :func:`time_call` (warm-up calls excluded,
several repeats, the median reported) and runs through :func:`main`: the options of
:func:`parser` (``--json PATH`` among them), then its measurement, then its report printed and
its figures, with :func:`machine_info` beside them, written as JSON. On a shared machine
absolute times drift with the load, so benchmarks report ratios measured in one run.

>>> t = time_call(lambda: sum(range(1000)), repeats=3, warmup=1)
>>> t.repeats, t.median_s > 0
(3, True)
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import datetime
import importlib.metadata
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from vocal_jax import process

DEFAULT_REPEATS = 5
DEFAULT_WARMUP = 1
RSS_SAMPLE_INTERVAL_S = 0.001  # sampling period of the peak-RSS thread
_PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


@dataclasses.dataclass(frozen=True)
class Timing:
    """Wall-clock seconds of the timed repeats (warm-up excluded).

    ``peak_rss_bytes`` is the largest rise of the process's resident memory during one more,
    untimed call, when :func:`time_call` was asked to track it.
    """

    median_s: float
    min_s: float
    max_s: float
    repeats: int
    warmup: int
    peak_rss_bytes: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def block(result: Any) -> Any:
    """Waits for asynchronous results: every leaf with ``block_until_ready`` (JAX arrays)."""
    leaves = result if isinstance(result, (list, tuple)) else [result]
    for leaf in leaves:
        if isinstance(leaf, (list, tuple, dict)):
            block(list(leaf.values()) if isinstance(leaf, dict) else leaf)
        elif hasattr(leaf, "block_until_ready"):
            leaf.block_until_ready()
    return result


def time_call(
    fn: Callable[[], Any],
    *,
    repeats: int = DEFAULT_REPEATS,
    warmup: int = DEFAULT_WARMUP,
    sync: Callable[[Any], Any] = block,
    budget_s: float | None = None,
    track_memory: bool = False,
) -> Timing:
    """Times ``fn()`` (``sync`` of its result included), after ``warmup`` untimed calls.

    Args:
      fn: the call to time, with no arguments (close over the inputs).
      repeats: timed calls; the median is the figure to report.
      warmup: untimed calls first (compilation, allocator warm-up).
      sync: called on each result inside the timed region, so asynchronous work is counted.
      budget_s: if set, fewer repeats (at least one) when the last warm-up call shows that
        ``repeats`` of them would take longer than this; slow reference code stays bounded.
      track_memory: also measure :func:`peak_rss_bytes` in one extra, untimed call.

    Returns:
      The :class:`Timing`.
    """
    last = None
    for _ in range(warmup):
        start = time.perf_counter()
        sync(fn())
        last = time.perf_counter() - start
    if budget_s is not None and last:
        repeats = max(1, min(repeats, int(budget_s // last)))
    times: list[float] = []
    for _ in range(repeats):
        start = time.perf_counter()
        sync(fn())
        times.append(time.perf_counter() - start)
    # Memory is sampled in one more, untimed call: the sampler thread must not slow the timing.
    peak = peak_rss_bytes(fn, sync=sync) if track_memory else None
    return Timing(statistics.median(times), min(times), max(times), repeats, warmup, peak)


class Rounds:
    """Seconds of single timed calls by key, one per round, with the 1-minute load average at each start.

    For benchmarks that interleave what they compare call by call, so that all see the same
    machine load, and report medians over rounds.

    >>> rounds = Rounds()
    >>> for _ in range(3):
    ...     _ = rounds.time("sum", lambda: sum(range(1000)))
    >>> entry = rounds.entry("sum", 1000)
    >>> len(entry["seconds_rounds"]), entry["per_s"] > 0
    (3, True)
    """

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = {}
        self.loads: dict[str, list[float]] = {}

    def time(self, key: str, fn: Callable[[], Any], *, sync: Callable[[Any], Any] = block) -> Any:
        """Call ``fn`` once (``sync`` of its result included), record its seconds; returns its result."""
        self.loads.setdefault(key, []).append(round(os.getloadavg()[0], 2))
        start = time.perf_counter()
        result = sync(fn())
        self.seconds.setdefault(key, []).append(time.perf_counter() - start)
        return result

    def entry(self, key: str, units: int) -> dict[str, Any]:
        """``units`` per second at the median over rounds, with every round's seconds and load."""
        med = statistics.median(self.seconds[key])
        return {"per_s": units / med, "seconds_median": med, "seconds_rounds": self.seconds[key], "load_1m_at_start": self.loads[key]}


class _RssSampler:
    """Context manager: the largest rise of this process's RSS above its value at entry."""

    def __init__(self, interval_s: float = RSS_SAMPLE_INTERVAL_S) -> None:
        self.interval_s = interval_s
        self.peak_rise = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "_RssSampler":
        _release_free_heap()  # else freed-but-kept heap pages hide new allocations
        self._base = _rss_bytes()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_rise = max(self.peak_rise, _rss_bytes() - self._base)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_rise = max(self.peak_rise, _rss_bytes() - self._base)
            self._stop.wait(self.interval_s)


def peak_rss_bytes(fn: Callable[[], Any], *, sync: Callable[[Any], Any] = block) -> int:
    """Largest rise of the process's resident memory while ``fn()`` runs (CPU, any framework).

    Sampled every ``RSS_SAMPLE_INTERVAL_S``: a spike shorter than that can be missed.
    """
    with _RssSampler() as sampler:
        sync(fn())
    return sampler.peak_rise


def xla_memory(compiled: Any) -> dict[str, int]:
    """Buffer sizes XLA assigned to a compiled JAX computation (any backend).

    Args:
      compiled: ``jax.jit(f).lower(*args).compile()``.

    Returns:
      argument, output and temp bytes; temp is the scratch the computation needs at its peak.
    """
    stats = compiled.memory_analysis()
    return {
        "argument_bytes": int(stats.argument_size_in_bytes),
        "output_bytes": int(stats.output_size_in_bytes),
        "temp_bytes": int(stats.temp_size_in_bytes),
    }


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE_BYTES


def _release_free_heap() -> None:
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: RSS rises may then be under-counted
        pass


@contextlib.contextmanager
def hide_main_from_workers() -> Iterator[None]:
    """Spawned worker processes import what the CLI's import, not what the benchmark imports.

    A "spawn" child runs the parent's main script (``__main__.__file__``, or its module
    ``__spec__``) before its first task. The ``vocal-jax`` console script imports
    ``vocal_jax.cli`` (0.2 s); a benchmark imports JAX, flax, orbax or torch, seconds per
    worker that the real command does not pay. The workers need nothing from the script, so
    inside this block its main module is hidden from them.
    """
    main_module = sys.modules["__main__"]
    saved = {k: main_module.__dict__[k] for k in ("__file__", "__spec__") if k in main_module.__dict__}
    main_module.__dict__.pop("__file__", None)
    main_module.__spec__ = None
    try:
        yield
    finally:
        main_module.__dict__.update(saved)


def machine_info(packages: Sequence[str] = ("jax", "jaxlib", "numpy")) -> dict[str, Any]:
    """The machine, the software versions and the commit, to store beside the figures."""
    info: dict[str, Any] = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": _cpu_model(),
        "cpu_cores_usable": len(os.sched_getaffinity(0)),
        "memory_gib": round(os.sysconf("SC_PHYS_PAGES") * _PAGE_BYTES / 2**30, 1),
        "load_average_1m": round(os.getloadavg()[0], 2),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),  # glibc.malloc.hugetlb=1: huge pages (vocal_jax.process)
        "versions": {},
        "git_commit": _git_commit(),
    }
    for name in packages:
        try:
            info["versions"][name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            info["versions"][name] = None
    try:
        import jax

        info["jax_devices"] = [str(d) for d in jax.devices()]
    except Exception as err:  # noqa: BLE001 - a broken backend is a fact worth recording
        info["jax_devices"] = f"unavailable: {err}"
    return info


def _cpu_model() -> str:
    """``model name`` with the family, model and widest vector units: "AMD EPYC" names a Zen 3 and a Zen 5."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor says it for all
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        return platform.processor() or "unknown"
    flags = set(fields.get("flags", "").split())
    detail = [f"family {fields['cpu family']} model {fields['model']}"] if {"cpu family", "model"} <= fields.keys() else []
    detail += [unit for unit in ("amx_bf16", "avx512f", "avx2") if unit in flags][:1]  # the widest
    name = fields.get("model name") or platform.processor() or "unknown"
    return f"{name} ({', '.join(detail)})" if detail else name


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=pathlib.Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


Column = tuple[str, str, str]  # (row key, header, format spec such as ".2f")


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[Column]) -> str:
    """A plain-text table; missing or None cells print as "—".

    >>> print(format_table([{"n": 8, "t": 0.5}], [("n", "n", "d"), ("t", "time s", ".2f")]))
    n  time s
    8    0.50
    """
    header = [h for _, h, _ in columns]
    body = [[_cell(row.get(key), fmt) for key, _, fmt in columns] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(header, widths)))]
    for r in body:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(line.rstrip() for line in lines)


def _cell(value: Any, fmt: str) -> str:
    if value is None:
        return "—"
    if isinstance(value, str):
        return value
    return format(value, fmt)


def write_json(path: str | os.PathLike[str], payload: dict[str, Any]) -> pathlib.Path:
    """Writes ``payload`` as indented JSON (parents created); returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, sort_keys=False, default=str) + "\n")
    return path


def parser(doc: str) -> argparse.ArgumentParser:
    """A benchmark's options: ``doc`` (its module docstring) as the help, and ``--json``.

    Figures kept in the repository go to ``benchmarks/results/NAME.json``; trial runs should
    write elsewhere (or nowhere), so the kept figures are not replaced by a quick run's.
    """
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], epilog=doc.split("\n\n", 1)[-1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=pathlib.Path, help="also write the figures here as JSON (kept ones: benchmarks/results/NAME.json)")
    return p


def main(
    options: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], dict[str, Any]],
    report: Callable[[dict[str, Any]], str],
    argv: Sequence[str] | None = None,
    *,
    packages: Sequence[str] = ("jax", "jaxlib", "numpy"),
) -> dict[str, Any]:
    """Parse ``argv``, measure with ``run``, print ``report`` of the figures, write ``--json``.

    The figures get a ``"machine"`` record (:func:`machine_info` of ``packages``) unless
    ``run`` took its own, for example before its work loaded the machine. Run from the command
    line (``argv`` None), the benchmark first starts again as ``vocal-jax`` does, with huge pages
    for the host's buffers where they are offered (:func:`vocal_jax.process.exec_with_huge_pages`),
    so what it measures in its own process is what the command runs.

    Returns:
      The figures, as written.
    """
    if argv is None:
        process.exec_with_huge_pages()
    args = options.parse_args(argv)
    payload = run(args)
    payload.setdefault("machine", machine_info(packages))
    print(report(payload))
    if args.json is not None:
        write_json(args.json, payload)
    return payload
