"""Milliseconds per frame of a training drive's window against the full frame (issue 19 item 2).

For each world family asked (default street, downtown, countryside), frames spread over a
seeded car-like drive are drawn by :class:`vocal_jax.synth.dataset.Frames` with the family's
own camera (traffic, shutter, lens, vignetting, exposure, noise: what ``vocal-jax synth``
draws per frame, PNG writing aside) at ``--size``, full size and as the window a training
drive is rendered as (:func:`vocal_jax.synth.dataset.centred_window` of the default flow
window: the 224 crop plus ``FlowWindow``'s margin). Rounds alternate the two, one core, one
thread; the median of each is reported, and their ratio (the load-independent figure). Also the
world build time and its materials' share (``scene.make_materials``), which every sequence
pays once whatever its window.

Example::

    taskset -c 0 python benchmarks/render_window.py --frames 10 --repeats 3 --json out.json
"""

from __future__ import annotations

import os

# One thread everywhere, set before numpy and OpenCV load their thread pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax.config import parse_size  # noqa: E402
from vocal_jax.flow import FarnebackParams, FlowWindow  # noqa: E402
from vocal_jax.synth import dataset, scene, worlds  # noqa: E402
from vocal_jax.synth.paths import car_path  # noqa: E402


def family_times(name: str, *, size: tuple[int, int], window: tuple[int, int, int, int], frames: int, repeats: int, seed: int, drive: int) -> dict[str, float]:
    fam = worlds.family(name)
    poses = car_path(max(drive, frames), seed=seed)
    start = time.perf_counter()
    scene.make_materials(np.random.default_rng(seed), fam, seed=seed)
    materials_s = time.perf_counter() - start
    start = time.perf_counter()
    world = scene.build_world(poses, seed=seed, family=fam)
    build_s = time.perf_counter() - start
    k = dataset.kitti_intrinsics(size)
    chosen = list(range(0, len(poses), max(len(poses) // frames, 1)))[:frames]

    def draw(win: tuple[int, int, int, int] | None) -> float:
        frames_of = dataset.Frames(world, poses, k, size, family=fam, effects=fam.camera, seed=seed, window=win)
        start = time.perf_counter()
        for i in chosen:
            frames_of(i)
        return (time.perf_counter() - start) / len(chosen)

    draw(None), draw(window)  # warm-up
    full, part = [], []
    for _ in range(repeats):  # alternated, so a load change hits both
        full.append(draw(None))
        part.append(draw(window))
    full_s, part_s = statistics.median(full), statistics.median(part)
    return {
        "world_build_s": build_s, "materials_s": materials_s, "materials_share_of_build": materials_s / build_s,
        "full_frame_ms": full_s * 1e3, "window_frame_ms": part_s * 1e3, "full_over_window": full_s / part_s,
    }


def run(args) -> dict[str, Any]:
    if args.cpu >= 0:
        os.sched_setaffinity(0, {args.cpu})
    cv2.setNumThreads(1)
    width, height = args.size
    window = FlowWindow()
    window = dataset.centred_window(args.size, window.crop, window.region(height, width), 1 << FarnebackParams().levels)
    if window is None:
        raise SystemExit(f"no window smaller than the {width}×{height} frame holds the flow region")
    out: dict[str, Any] = {"size": list(args.size), "window": list(window), "pixel_ratio": width * height / (window[2] * window[3]),
                           "cpus": sorted(os.sched_getaffinity(0)), "families": {}}
    for name in args.families:
        out["families"][name] = family_times(name, size=args.size, window=window, frames=args.frames, repeats=args.repeats, seed=args.seed, drive=args.drive)
    return out


def report(results: dict[str, Any]) -> str:
    rows = [{"family": name, **figures} for name, figures in results["families"].items()]
    size, window = results["size"], results["window"]
    return (f"windowed training frames at {size[0]}x{size[1]}: window {window} ({results['pixel_ratio']:.2f}x fewer pixels), CPUs {results['cpus']}\n"
            + harness.format_table(rows, [("family", "family", "s"), ("full_frame_ms", "full ms/frame", ".1f"), ("window_frame_ms", "window ms/frame", ".1f"),
                                          ("full_over_window", "full/window", ".2f"), ("world_build_s", "build s", ".2f"), ("materials_s", "materials s", ".2f")]))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--families", nargs="+", default=["street", "downtown", "countryside"], choices=sorted(worlds.FAMILIES))
    p.add_argument("--frames", type=int, default=10, help="frames per timing pass (default 10)")
    p.add_argument("--repeats", type=int, default=3, help="alternated timing passes of each after a warm-up (default 3)")
    p.add_argument("--drive", type=int, default=200, help="frames of the drive the timed frames are spread over (default 200)")
    p.add_argument("--size", type=parse_size, default=(1241, 376), help="WIDTHxHEIGHT (default 1241x376)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cpu", type=int, default=0, help="pin to this CPU (default 0); -1 leaves the affinity alone")
    return harness.main(p, run, report, argv, packages=("numpy", "scipy", "opencv-python-headless"))


if __name__ == "__main__":
    main()
