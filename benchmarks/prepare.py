"""Flow preparation throughput: Farneback flow pairs/s for 1…K worker processes.

The code timed is ``vocal_jax.data.cache.prepare`` (what ``vocal-jax prepare`` and the first
``vocal-jax train`` run): read the PNGs, Farneback flow (docs/conventions.md §3 parameters) at full frame
size, centre crop + resize to the network window, chunked ``.npy`` files, assembly and
manifest. Each worker count prepares the same rendered sequences into a fresh cache folder,
so nothing is reused between counts. Scaling efficiency is ``rate(K) / (K · rate(1))``;
the target is at least 0.9 up to the core count.

The frames are rendered once by ``vocal-jax synth``'s code (``data.synthetic.synthesize``)
at the KITTI size, or taken from ``--data ROOT`` (a KITTI-layout root, e.g. real KITTI).

    python benchmarks/prepare.py --json out.json            # 1 … usable cores
    python benchmarks/prepare.py --data /data/kitti --sequences 00 --workers 1 2 4 8
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from benchmarks import harness  # noqa: E402
from vocal_jax.data import cache, kitti  # noqa: E402
from vocal_jax.synth.dataset import synthesize  # noqa: E402
from vocal_jax.flow import FlowWindow  # noqa: E402

PACKAGES = ("numpy", "opencv-python-headless")
TARGET = 0.9


def time_prepare(root: pathlib.Path, sequences: Sequence[str], *, workers: int, chunk: int, window: FlowWindow) -> float:
    """Seconds of one from-scratch ``cache.prepare`` of ``sequences`` with ``workers`` workers."""
    with tempfile.TemporaryDirectory(prefix="vocal-prepare-") as tmp:
        start = time.perf_counter()
        status = cache.prepare(root, tmp, sequences, window=window, workers=workers, chunk=chunk, progress=False)
        seconds = time.perf_counter() - start
    assert set(status.values()) == {"computed"}, status
    return seconds


def run(args: argparse.Namespace) -> dict[str, Any]:
    window = FlowWindow(args.flow_mode, args.crop, args.input_size)
    with tempfile.TemporaryDirectory(prefix="vocal-frames-") as tmp:
        root = args.data
        if root is None:
            root = pathlib.Path(tmp)
            width, height = (int(v) for v in args.size.split("x"))
            synthesize(root, args.sequences, frames=args.frames, seed=0, size=(width, height), progress=False)
        pairs = sum(len(kitti.open_sequence(root, s)) - 1 for s in args.sequences)
        workers = args.workers or list(range(1, len(os.sched_getaffinity(0)) + 1))
        # Rounds interleave the worker counts, so a drift in the machine's speed (a shared VM)
        # touches every count alike; the median round is reported.
        times: dict[int, list[float]] = {k: [] for k in workers}
        for _ in range(args.repeats):
            for k in workers:
                times[k].append(time_prepare(root, args.sequences, workers=k, chunk=args.chunk, window=window))
    results: dict[str, Any] = {}
    base = None
    for k in workers:
        seconds = statistics.median(times[k])
        rate = pairs / seconds
        base = base or rate / k  # the first count is the reference (1 unless told otherwise)
        results[str(k)] = {"pairs": pairs, "seconds": seconds, "seconds_all": times[k], "pairs_per_s": rate, "efficiency": rate / (k * base)}
    rows = [{"k": int(k), "rate": r["pairs_per_s"], "eff": r["efficiency"], "s": r["seconds"]} for k, r in results.items()]
    table = harness.format_table(rows, [("k", "workers", "d"), ("rate", "pairs/s", ".2f"), ("eff", "efficiency", ".2f"), ("s", "seconds", ".1f")])
    return {
        "config": {"sequences": list(args.sequences), "frames": args.frames, "size": args.size, "chunk": args.chunk,
                   "window": [window.mode, window.crop, window.size], "repeats": args.repeats, "data": str(args.data) if args.data else None,
                   "target_efficiency": TARGET},
        "workers": results, "table": table,
    }


def report(payload: dict[str, Any]) -> str:
    c = payload["config"]
    return (f"{len(c['sequences'])} × {c['frames']} frames at {c['size']}, window {c['window']}, chunk {c['chunk']}, "
            f"load {payload['machine']['load_average_1m']}\n{payload['table']}")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--data", type=pathlib.Path, help="KITTI-layout root to read (default: render frames)")
    p.add_argument("--sequences", nargs="+", default=["00", "01"])
    p.add_argument("--frames", type=int, default=201, help="frames per rendered sequence")
    p.add_argument("--size", default="1241x376", help="rendered frame size WxH")
    p.add_argument("--workers", type=int, nargs="+", help="worker counts (default 1 … usable cores)")
    p.add_argument("--chunk", type=int, default=20, help="pairs per work item")
    p.add_argument("--flow-mode", default="crop_resize", choices=("crop", "resize", "crop_resize"))
    p.add_argument("--crop", type=int, default=224)
    p.add_argument("--input-size", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    return harness.main(p, run, report, argv, packages=PACKAGES)


if __name__ == "__main__":
    main()
