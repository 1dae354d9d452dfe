"""Frames per second of the synthetic renderer, and rotation recovery on a replayed trajectory.

Speed: frames of a car-like drive (:func:`vocal_jax.synth.paths.car_path`) through its world,
rendered at ``--size`` on one core: the script pins itself to CPU ``--cpu`` and runs OpenCV
and the BLAS/OpenMP pools with one thread. One warm-up pass, then ``--repeats`` passes over the
same frames; medians are reported. Figures:

- world build time (layout, textures, clearance checks) for the drive;
- render frames/s (``render`` alone) and synthesize frames/s (render + PNG encode + atomic
  write, what ``vocal-jax synth`` does per frame), with their ratio to the 10 frames/s target;
- the same-run reference: one full-frame ``cv2.warpPerspective`` (linear, wrap borders) from a
  2048² texture, so a frame's cost can also be quoted as a load-independent ratio.

Geometry (``--poses FILE``, a KITTI pose file of 12 or 13 columns): its first ``--pose-frames``
poses are replayed through a world built around them; for every consecutive pair the classical
baseline's step (:func:`vocal_jax.baselines.pair_motion`: Shi–Tomasi corners tracked with
pyramidal Lucas–Kanade and a forward–backward check, ``cv2.findEssentialMat`` with USAC_MAGSAC,
and plain RANSAC for comparison, 0.5 px, then ``cv2.recoverPose``) gives a rotation, compared
with the true relative rotation.

Example::

    taskset -c 0 python benchmarks/render.py --frames 60 --repeats 5 --poses /tmp/kitti_gt/00.txt --json out.json
"""

from __future__ import annotations

import os

# One thread everywhere, set before numpy and OpenCV load their thread pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax import baselines, geometry  # noqa: E402
from vocal_jax.config import parse_size  # noqa: E402
from vocal_jax.data import kitti  # noqa: E402
from vocal_jax.synth import dataset, scene  # noqa: E402
from vocal_jax.synth.paths import car_path  # noqa: E402
from vocal_jax.synth.render import render  # noqa: E402

TARGET_FPS = 10.0
"""The issue's speed target at 1241×376 on one core."""


def speed(*, frames: int, repeats: int, size: tuple[int, int], seed: int, drive: int) -> dict[str, float]:
    """Timings of world building, rendering and writing ``frames`` frames spread evenly over a
    seeded car-like drive of ``drive`` frames."""
    poses = car_path(max(drive, frames), seed=seed)
    start = time.perf_counter()
    world = scene.build_world(poses, seed=seed)
    build_s = time.perf_counter() - start
    k = dataset.kitti_intrinsics(size)
    # Spread over the drive: its variety of views rather than consecutive near-identical ones.
    chosen = poses[:: max(len(poses) // frames, 1)][:frames]

    def render_all() -> None:
        for pose in chosen:
            render(world, pose, k, size)

    with tempfile.TemporaryDirectory() as tmp:

        def render_and_write() -> None:
            for i, pose in enumerate(chosen):
                kitti.write_image(Path(tmp) / f"{i:06d}.png", render(world, pose, k, size)[0])

        render_s = harness.time_call(render_all, repeats=repeats).median_s / len(chosen)
        write_s = harness.time_call(render_and_write, repeats=repeats).median_s / len(chosen)

    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (2048, 2048), dtype=np.uint8)
    h = np.array([[1.3, 0.2, 50.0], [0.1, 0.9, 30.0], [1e-4, 2e-4, 1.0]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    warp_s = harness.time_call(lambda: cv2.warpPerspective(texture, h, size, flags=flags, borderMode=cv2.BORDER_WRAP), repeats=20 * repeats).median_s
    return {
        "drive_frames": float(len(poses)),
        "world_polygons": float(len(world.vertices)),
        "world_build_s": build_s,
        "render_fps": 1.0 / render_s,
        "synthesize_fps": 1.0 / write_s,
        "render_fps_over_target": 1.0 / render_s / TARGET_FPS,
        "synthesize_fps_over_target": 1.0 / write_s / TARGET_FPS,
        "full_frame_warp_ms": warp_s * 1e3,
        "render_frame_in_full_frame_warps": render_s / warp_s,
    }


def rotation_errors(images: list[np.ndarray], poses: np.ndarray, k: np.ndarray, *, method: int) -> np.ndarray:
    """(n − 1,) degrees between the classical baseline's essential-matrix rotation and the true one."""
    errors = []
    for a, b, rel in zip(images[:-1], images[1:], geometry.relative_motions(poses)):
        est = baselines.pair_motion(a, b, k, method=method)
        errors.append(np.degrees(geometry.rotation_angle(est.motion[:3, :3].T @ rel[:3, :3])))
    return np.array(errors)


def replay(pose_file: Path, *, frames: int, seed: int) -> dict[str, float]:
    """Rotation recovery on the first ``frames`` poses of a real trajectory, replayed."""
    poses = kitti.read_poses(pose_file)[:frames]
    labels = geometry.relative_6dof(poses)
    with tempfile.TemporaryDirectory() as tmp:
        dataset.synthesize(tmp, ["00"], frames=None, seed=seed, poses=poses, progress=False)
        seq = kitti.open_sequence(tmp, "00")
        images = [kitti.read_image(p) for p in seq.images]
    out: dict[str, float] = {"frames": float(len(poses)), "max_abs_heading_change_rad": float(np.abs(labels[:, 4]).max())}
    for name, method in (("magsac", cv2.USAC_MAGSAC), ("ransac", cv2.RANSAC)):
        err = rotation_errors(images, seq.poses, seq.intrinsics, method=method)
        out |= {f"{name}_median_deg": float(np.median(err)), f"{name}_mean_deg": float(err.mean()), f"{name}_p90_deg": float(np.percentile(err, 90))}
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.cpu >= 0:
        os.sched_setaffinity(0, {args.cpu})
    cv2.setNumThreads(1)
    results: dict[str, Any] = {"size": list(args.size), "cpus": sorted(os.sched_getaffinity(0)), "opencv_threads": cv2.getNumThreads()}
    results["speed"] = speed(frames=args.frames, repeats=args.repeats, size=args.size, seed=args.seed, drive=args.drive)
    if args.poses is not None:
        results["replay"] = {"pose_file": str(args.poses), **replay(args.poses, frames=args.pose_frames, seed=args.seed)}
    return results


def report(results: dict[str, Any]) -> str:
    rows = [{"figure": f"{section}: {key}", "value": value} for section in ("speed", "replay") for key, value in results.get(section, {}).items() if key != "pose_file"]
    size = results["size"]
    return (f"render benchmark at {size[0]}x{size[1]}, CPUs {results['cpus']}, OpenCV threads {results['opencv_threads']}\n"
            + harness.format_table(rows, [("figure", "figure", "s"), ("value", "value", ".4g")]))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--frames", type=int, default=60, help="frames per timing pass (default 60)")
    p.add_argument("--repeats", type=int, default=5, help="timing passes after a warm-up (default 5)")
    p.add_argument("--drive", type=int, default=300, help="frames of the drive the timed frames are spread over (default 300)")
    p.add_argument("--size", type=parse_size, default=(1241, 376), help="WIDTHxHEIGHT (default 1241x376)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cpu", type=int, default=0, help="pin to this CPU (default 0); -1 leaves the affinity alone")
    p.add_argument("--poses", type=Path, help="KITTI pose file to replay for the rotation-recovery figure")
    p.add_argument("--pose-frames", type=int, default=200, help="poses of --poses replayed (default 200)")
    return harness.main(p, run, report, argv, packages=("numpy", "scipy", "opencv-python-headless"))


if __name__ == "__main__":
    main()
