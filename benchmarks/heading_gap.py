"""Which part of the flow window carries a trained model's heading error on a real clip.

On the real on-ramp (KITTI 01, frames 0–50) the default reads the sharp turns about 3× worse
than it reads sharp turns on our renders, even when the renders replay the clip's own motion
(benchmarks/RESULTS.md, "Real clips"). This benchmark finds where in the window the difference
is. It takes the clip's pairs that turn at least ``--min-turn`` degrees (pitch, the heading:
docs/conventions.md §2) and renders the same motion in each of ``--worlds`` (the clip's
ground-truth poses replayed by the simulator, the run's frame size). For every source (real,
each world; the clip is read as it is, so its camera should be the run's, as 01's is) and
every band of the model's window (the top, middle and bottom thirds of the centre crop):

- **Farneback**: the median horizontal flow over the band divided by the median horizontal
  flow that the true rotation alone gives there (points at infinity), and the share of "dead"
  pixels (|flow| < 1 px). On the band at the horizon both are nearly the rotation's.
- **The model**: the run's reading of the turn (predicted ÷ true pitch, median and quartiles),
  its heading error (degrees, median), its forward-speed ratio and forward-speed error (%,
  median of |predicted − true| ÷ true z), on the pairs as they are and
  on hybrids: the real window with one band taken from a render of the same pair, the render
  with that band taken from the real window, and the real window with the band zeroed. A band
  whose swap moves the reading towards the render's carries the gap.

Run::

    python benchmarks/heading_gap.py --run runs/synthetic --json benchmarks/results/heading_gap.json

KITTI's camera looks a little below the direction of travel, the renders' along it: with
``--camera-pitch DEG`` (01's is 0.8625, 06's 1.2217) the clip is first turned to the renders'
mount, frames and poses, as ``vocal-jax eval --camera-pitch`` turns it (docs/conventions.md §3).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import harness  # noqa: E402

from vocal_jax import geometry  # noqa: E402
from vocal_jax.data import kitti  # noqa: E402
from vocal_jax.data.cache import sequence_camera  # noqa: E402
from vocal_jax.flow import FlowWindow, cut_window, pair_flow, to_camera  # noqa: E402
from vocal_jax.predict import LoadedRun, flow_batches, load_run, predict_trajectory  # noqa: E402
from vocal_jax.synth.dataset import synthesize  # noqa: E402

KITTI_REAL = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-real"
BANDS = ("top", "middle", "bottom")
DEAD_PX = 1.0
PITCH = 4  # the heading's index among the six DoFs (docs/conventions.md §2)


def rotation_flow_u(k: np.ndarray, rotation: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(len(rows), len(cols)) horizontal flow (px) of points at infinity under ``rotation``."""
    u, v = np.meshgrid(cols.astype(np.float64), rows.astype(np.float64))
    ray = np.linalg.solve(k, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    q = k @ (rotation @ ray)
    return (q[0] / q[2] - u.ravel()).reshape(u.shape)


def turned_sequence(seq: kitti.KittiSequence, pitch_deg: float, folder: pathlib.Path) -> kitti.KittiSequence:
    """The clip as a camera on the same car mounted ``pitch_deg`` higher would see it, as ``eval
    --camera-pitch`` sees it: every frame turned (``K·R·K⁻¹``, written under ``folder``) and the
    poses put in the turned camera's axes, so the renders replay the motion a level camera makes."""
    level = sequence_camera(seq)
    source = dataclasses.replace(level, pitch=float(np.radians(pitch_deg)))
    folder.mkdir(parents=True, exist_ok=True)
    images = []
    for path in seq.images:
        images.append(folder / path.name)
        cv2.imwrite(str(images[-1]), to_camera(kitti.read_image(path), source, level))
    # change_frame's rotation takes its result's axes to its input's: level → source is rotation_toᵀ.
    poses = geometry.change_frame(seq.poses, source.rotation_to(level).T)
    return dataclasses.replace(seq, images=tuple(images), poses=poses)


def window_flows(seq: kitti.KittiSequence, pairs: np.ndarray, window: FlowWindow) -> tuple[np.ndarray, np.ndarray]:
    """The network windows of ``pairs`` (P, S, S, 2), and the crop at full resolution (P, C, C, 2).

    Farneback runs once a pair, on the run's region; the network window is that crop cut as the
    run cuts it (a C×C field's centre C×C window is itself).
    """
    full = FlowWindow("crop", window.crop, window.crop, margin=window.margin, equalize=window.equalize)
    frames = {i: kitti.read_image(seq.images[i]) for i in sorted({*pairs, *(pairs + 1)})}
    crop = np.stack([pair_flow(frames[i], frames[i + 1], full) for i in pairs])
    return np.stack([cut_window(c, window) for c in crop]), crop


def band_rows(size: int) -> dict[str, slice]:
    """The window's thirds, top to bottom."""
    return {name: slice(b * size // 3, (b + 1) * size // 3) for b, name in enumerate(BANDS)}


def farneback_bands(seq: kitti.KittiSequence, pairs: np.ndarray, crop_flow: np.ndarray, crop: int) -> dict[str, dict[str, float]]:
    """Per band: median over pairs of Farneback's ÷ the rotation's horizontal flow, dead share."""
    k = seq.intrinsics
    h, w = kitti.read_image(seq.images[0]).shape
    top, left = (h - crop) // 2, (w - crop) // 2
    rows, cols = np.arange(top, top + crop), np.arange(left, left + crop)
    # A direction of camera i is seen by camera i + 1 turned by the transpose of the motion's rotation.
    rotations = np.swapaxes(geometry.relative_motions(seq.poses)[pairs, :3, :3], 1, 2)
    out: dict[str, dict[str, float]] = {}
    for name, sl in band_rows(crop).items():
        ratios, dead = [], []
        for p in range(len(pairs)):
            ru = rotation_flow_u(k, rotations[p], rows[sl], cols)
            f = crop_flow[p, sl]
            ratios.append(float(np.median(f[..., 0]) / np.median(ru)))
            dead.append(float(np.mean(np.hypot(f[..., 0], f[..., 1]) < DEAD_PX)))
        out[name] = {"rotation_ratio": float(np.median(ratios)), "dead_share": float(np.median(dead))}
    return out


def reading(run: LoadedRun, flows: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """The model's turn ratio (median, quartiles), heading error (deg) and speed ratio on ``flows``."""
    motion = predict_trajectory(run, flow_batches(list(flows), run.batch_size), keep_features=False).motion
    ratio = motion[:, PITCH] / truth[:, PITCH]
    q1, q2, q3 = np.percentile(ratio, [25, 50, 75])
    return {
        "turn_ratio": float(q2), "turn_ratio_q1": float(q1), "turn_ratio_q3": float(q3),
        "heading_err_deg": float(np.degrees(np.median(np.abs(motion[:, PITCH] - truth[:, PITCH])))),
        "speed_ratio": float(np.median(motion[:, 2] / truth[:, 2])),
        "speed_err_pct": float(100.0 * np.median(np.abs(motion[:, 2] - truth[:, 2]) / np.abs(truth[:, 2]))),
    }  # fmt: skip


def run(args: argparse.Namespace) -> dict[str, Any]:
    cv2.setNumThreads(1)
    model = load_run(args.run)
    window = model.window
    if window.mode == "resize":
        raise SystemExit(f"{args.run}: trained on the whole frame resized (flow_mode resize); this benchmark cuts the window's thirds of a centre crop")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="vocal-heading-gap-") as tmp:
        real = kitti.open_sequence(args.kitti, args.sequence)
        if args.camera_pitch:
            real = turned_sequence(real, args.camera_pitch, pathlib.Path(tmp) / "turned")
        truth_all = geometry.relative_6dof(real.poses)
        pairs = np.flatnonzero(np.abs(np.degrees(truth_all[:, PITCH])) >= args.min_turn)
        if len(pairs) == 0:
            raise SystemExit(f"{args.kitti}/sequences/{args.sequence}: no pair turns {args.min_turn}° or more")
        truth = truth_all[pairs]
        h, w = kitti.read_image(real.images[0]).shape
        sources: dict[str, kitti.KittiSequence] = {"real": real}
        for world in args.worlds:
            root = pathlib.Path(tmp) / world
            synthesize(root, [args.sequence], frames=None, poses=real.poses, seed=args.seed, size=(w, h), progress=False, worlds=world)
            sources[world] = kitti.open_sequence(root, args.sequence)
        net: dict[str, np.ndarray] = {}
        for name, seq in sources.items():
            net[name], crop = window_flows(seq, pairs, window)
            rows.append({"source": name, "flows": "as they are", **reading(model, net[name], truth), "bands": farneback_bands(seq, pairs, crop, window.crop)})
            print(f"{name} done", flush=True)
    for world in args.worlds:
        for band, sl in band_rows(window.size).items():
            x = net["real"].copy()
            x[:, sl] = net[world][:, sl]
            rows.append({"source": "real", "flows": f"{band} from {world}", **reading(model, x, truth)})
            x = net[world].copy()
            x[:, sl] = net["real"][:, sl]
            rows.append({"source": world, "flows": f"{band} from real", **reading(model, x, truth)})
    for band, sl in band_rows(window.size).items():
        x = net["real"].copy()
        x[:, sl] = 0.0
        rows.append({"source": "real", "flows": f"{band} zeroed", **reading(model, x, truth)})
    config = {"run": str(args.run), "step": model.step, "kitti": str(args.kitti), "sequence": args.sequence, "min_turn_deg": args.min_turn,
              "camera_pitch_deg": args.camera_pitch}
    return {"config": {**config, "worlds": args.worlds, "seed": args.seed, "pairs": len(pairs)}, "rows": rows}


COLUMNS = [
    ("source", "source", "s"), ("flows", "flows", "s"), ("turn_ratio", "turn ratio", ".3f"), ("turn_ratio_q1", "q1", ".3f"),
    ("turn_ratio_q3", "q3", ".3f"), ("heading_err_deg", "heading err deg", ".3f"), ("speed_ratio", "speed ratio", ".3f"),
    ("speed_err_pct", "speed err %", ".1f"),
]


def report(payload: dict[str, Any]) -> str:
    m, c = payload["machine"], payload["config"]
    turned = f", turned {c['camera_pitch_deg']}° to the renders' mount" if c.get("camera_pitch_deg") else ""
    lines = [f"{m['cpu']} (commit {m.get('git_commit')}); {c['pairs']} pairs of {c['sequence']} turning ≥ {c['min_turn_deg']}°{turned}"]
    for row in payload["rows"]:
        if "bands" in row:
            bands = "  ".join(f"{b}: {v['rotation_ratio']:.2f} of the rotation, {v['dead_share']:.2f} dead" for b, v in row["bands"].items())
            lines.append(f"Farneback, {row['source']}: {bands}")
    return "\n".join(lines) + "\n" + harness.format_table(payload["rows"], COLUMNS)


def options() -> argparse.ArgumentParser:
    p = harness.parser(__doc__)
    p.add_argument("--run", type=pathlib.Path, required=True, help="a trained run folder")
    p.add_argument("--kitti", type=pathlib.Path, default=KITTI_REAL, help="KITTI-layout root of the real clip")
    p.add_argument("--sequence", default="01")
    p.add_argument("--worlds", nargs="+", default=["street", "suburb"], help="families to render the clip's motion in")
    p.add_argument("--min-turn", type=float, default=1.5, help="degrees of heading change a pair at least")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera-pitch", type=float, default=0.0, metavar="DEG",
                   help="the clip's camera looks DEG below the renders' (eval --camera-pitch): its frames and poses are turned to the renders' level mount first")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return harness.main(options(), run, report, argv, packages=("jax", "numpy", "opencv-python-headless"))


if __name__ == "__main__":
    main()
