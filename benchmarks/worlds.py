"""The world families side by side: a gallery of frames and flows, and what each costs to render.

For each family of :data:`vocal_jax.synth.worlds.FAMILIES`, a drive of the ``kitti`` motion
prior through a world of that family (seed ``--seed``), drawn by the code ``vocal-jax synth``
runs (:class:`vocal_jax.synth.dataset.Frames`: static world, traffic layer, the family's
camera). Written:

- ``--gallery``: one row per family, the frame (moving cars tinted red) beside the magnitude
  of Farneback's flow to the next frame (docs/conventions.md §3 parameters), at ``--size``;
- ``--json``: per family, the polygons, the vehicles, the share of pixels on moving cars, and
  the milliseconds a frame takes to draw at ``--size`` (median of ``--frames`` frames, on one
  OpenCV thread), with the ratio to the ``street`` family measured in the same run.

Example::

    python benchmarks/worlds.py --size 1241x376 --gallery benchmarks/results/worlds_gallery.jpg --json benchmarks/results/worlds.json
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax.config import parse_size  # noqa: E402
from vocal_jax.synth import dataset  # noqa: E402
from vocal_jax.synth.paths import DRIVES, car_path  # noqa: E402
from vocal_jax.synth.scene import build_world  # noqa: E402
from vocal_jax.synth.worlds import FAMILIES  # noqa: E402
from vocal_jax.flow import farneback  # noqa: E402

TILE_WIDTH = 620
"""Gallery tiles are scaled to this width."""


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Draw every family's drive, time its frames, and write the gallery if asked."""
    cv2.setNumThreads(1)
    k = dataset.kitti_intrinsics(args.size)
    rows, figures = [], {}
    for name, fam in FAMILIES.items():
        seed = dataset.sequence_seed(args.seed, name)
        poses = car_path(40 + args.frames + 2, seed=seed, prior=DRIVES["kitti"])
        world = build_world(poses, seed=seed, family=fam)
        draw = dataset.Frames(world, poses, k, args.size, family=fam, effects=fam.camera, seed=seed)
        times, shots = [], []
        for i in range(40, 40 + args.frames + 1):
            t0 = time.perf_counter()
            shots.append(draw(i))
            times.append(time.perf_counter() - t0)
        # The frame with the most moving car in view (a family without traffic: the first).
        j = int(np.argmax([s[2].mean() for s in shots[:-1]]))
        (img, _, moving), nxt = shots[j], shots[j + 1][0]
        flow = farneback(img, nxt)
        mag = np.clip(np.linalg.norm(flow, axis=-1) * 8.0, 0, 255).astype(np.uint8)
        frame = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        frame[moving] = (0.5 * frame[moving] + (0, 0, 127)).astype(np.uint8)
        row = np.concatenate([frame, cv2.applyColorMap(mag, cv2.COLORMAP_VIRIDIS)], axis=1)
        scale = TILE_WIDTH / args.size[0]
        row = cv2.resize(row, (2 * TILE_WIDTH, round(args.size[1] * scale)), interpolation=cv2.INTER_AREA)
        cv2.putText(row, name, (6, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 255, 255), 2)
        rows.append(row)
        figures[name] = {
            "polygons": int(len(world.vertices)),
            "vehicles": len(draw.vehicles),
            "moving_share": float(np.mean([s[2].mean() for s in shots])),
            "ms_per_frame": 1e3 * float(np.median(times)),
        }
    for fig in figures.values():
        fig["vs_street"] = fig["ms_per_frame"] / figures["street"]["ms_per_frame"]
    if args.gallery:
        args.gallery.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.gallery), np.concatenate(rows, axis=0), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return {"size": list(args.size), "frames": args.frames, "families": figures}


def report(payload: dict[str, Any]) -> str:
    rows = [{"family": name, **fig} for name, fig in payload["families"].items()]
    return harness.format_table(rows, [("family", "family", "s"), ("ms_per_frame", "ms/frame", ".1f"), ("vs_street", "× street", ".2f"),
                                       ("polygons", "polygons", "d"), ("vehicles", "vehicles", "d"), ("moving_share", "moving pixels", ".1%")])


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--size", type=parse_size, default=(1241, 376))
    p.add_argument("--frames", type=int, default=20, help="frames timed per family")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gallery", type=Path, default=None, help="write the gallery (JPEG) here")
    return harness.main(p, run, report, argv, packages=("numpy", "opencv-python-headless"))


if __name__ == "__main__":
    main()
