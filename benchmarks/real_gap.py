"""Where Farneback's errors on real KITTI frames differ from its errors on our renders, by region.

The model sees only Farneback's flow, so what matters about a rendered world is whether
Farneback errs on it as it errs on real frames. For each real clip (the KITTI-layout root
``--kitti``, by default ``../shared/data/kitti-real``: 01, a highway on-ramp; 06, a residential
street) and for renders of the same motion (its ground-truth poses replayed by the simulator in
each of ``--worlds``, depth maps on), every pair's flow (the paper's Farneback values, the full
frame) is compared with the true flow region by region:

- **road**: the region in front of the car, rows cy+50 … cy+150 and columns cx ± 120. On real
  frames its true flow is the ground plane's, 1.65 m under the camera (KITTI's mounting), moved
  by the ground-truth motion; on renders it is the depth map's (cars in the region included).
  With ``--tilt`` the real clips' plane is seen by a camera looking down by the angle the
  ground truth's translation makes with the optical axis (median over pairs: 0.86° on 01, 1.22°
  on 06), the car driving along the road; without it, by a camera looking along the plane.
- **sky**: on real frames, pixels above the horizon (row < cy − 30) brighter than 170 of 255 with
  no edge nearby, whose true flow is the rotation's alone (points at infinity); on renders, the
  pixels with infinite depth.
- **sides**: renders only (their depth is known): the columns outside cx ± 240, every depth.

Per region and pair: the median endpoint error (px), the median ratio of Farneback's magnitude
to the true one, the true magnitude; and what drives Farneback there: the median gradient
magnitude (Sobel, grey levels per pixel), texture (standard deviation of the Laplacian),
brightness, and the share of saturated pixels (≥ 250 or ≤ 5). Medians over pairs are reported.

With ``--equalize CLIP`` both frames are contrast-equalised first (CLAHE, tiles of
``vocal_jax.flow.EQUALIZE_TILE`` px, over the whole frame), as ``data.equalize`` does on the flow's
region.

Run::

    python benchmarks/real_gap.py --json benchmarks/results/real_gap.json
    python benchmarks/real_gap.py --equalize 4 --json benchmarks/results/real_gap_equalized.json
    python benchmarks/real_gap.py --equalize 4 --tilt --worlds --json benchmarks/results/real_gap_tilted.json
"""

from __future__ import annotations

import argparse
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
from vocal_jax.flow import equalize_contrast, farneback  # noqa: E402
from vocal_jax.synth.dataset import synthesize  # noqa: E402
from vocal_jax.synth.road import CAMERA_HEIGHT  # noqa: E402

KITTI_REAL = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-real"
ROAD_ROWS = (50, 150)  # below the principal point
ROAD_HALF_WIDTH = 120
SIDE_HALF_WIDTH = 240
SKY_ABOVE = 30
SKY_BRIGHT = 170
SKY_EDGE = 20.0  # Sobel magnitude: an edge (a tree, a pole) within the 5-pixel neighbourhood
SATURATED = (5, 250)


def _pixels(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))


def ground_depth(k: np.ndarray, h: int, w: int, height: float = CAMERA_HEIGHT, tilt: float = 0.0) -> np.ndarray:
    """(H, W) z-depth of the ground plane ``height`` below a camera looking down by ``tilt``
    (rad; inf above the horizon). A ray's point at depth Z lies Z·(dy·cos tilt + sin tilt) below
    the camera, dy = (v − cy) / fy."""
    _, v = _pixels(h, w)
    down = (v - k[1, 2]) / k[1, 1] * np.cos(tilt) + np.sin(tilt)
    with np.errstate(divide="ignore"):
        return np.where(down > 1e-6, height / np.maximum(down, 1e-12), np.inf)


def travel_tilt(poses: np.ndarray) -> float:
    """How far (rad) the camera looks below its direction of travel: the median over moving pairs
    of the angle the relative translation points above the optical axis (y is down)."""
    t = geometry.relative_motions(poses)[:, :3, 3]
    moving = np.linalg.norm(t, axis=1) > 0.1
    return float(np.median(np.arctan2(-t[moving, 1], t[moving, 2]))) if moving.any() else 0.0


def texture(img: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pixel gradient magnitude and Laplacian of a grey frame (float32)."""
    f = img.astype(np.float32)
    gx, gy = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    return {"grad": np.hypot(gx, gy) / 8.0, "lap": cv2.Laplacian(f, cv2.CV_32F, ksize=3)}


def region_masks(k: np.ndarray, img: np.ndarray, depth: np.ndarray | None, grad: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean (H, W) masks of the regions this benchmark scores (module docstring)."""
    h, w = img.shape
    u, v = _pixels(h, w)
    cx, cy = k[0, 2], k[1, 2]
    road = (v >= cy + ROAD_ROWS[0]) & (v < cy + ROAD_ROWS[1]) & (np.abs(u - cx) <= ROAD_HALF_WIDTH)
    if depth is None:
        edges = cv2.dilate((grad > SKY_EDGE).astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
        sky = (v < cy - SKY_ABOVE) & (img >= SKY_BRIGHT) & ~edges
        return {"road": road, "sky": sky}
    return {"road": road & np.isfinite(depth), "sky": ~np.isfinite(depth), "sides": (np.abs(u - cx) > SIDE_HALF_WIDTH) & np.isfinite(depth)}


def pair_rows(k: np.ndarray, prev: np.ndarray, nxt: np.ndarray, motion: np.ndarray, depth: np.ndarray | None,
              equalize: float = 0.0, tilt: float = 0.0) -> dict[str, dict[str, float]]:
    """Per region: the figures of one pair (module docstring); ``equalize``: the frames' CLAHE
    clip limit before Farneback (0: none; the texture figures are the frame's own); ``tilt``: the
    real camera's look below the road (rad; :func:`ground_depth`)."""
    h, w = prev.shape
    truth = geometry.rigid_flow(ground_depth(k, h, w, tilt=tilt) if depth is None else depth, motion, k)[0]
    seen = (equalize_contrast(prev, equalize), equalize_contrast(nxt, equalize)) if equalize else (prev, nxt)
    est = farneback(*seen).astype(np.float64)
    feats = texture(prev)
    out = {}
    for name, mask in region_masks(k, prev, depth, feats["grad"]).items():
        if mask.sum() < 50:
            continue
        t, e = truth[mask], est[mask]
        tm = np.linalg.norm(t, axis=1)
        moving = tm > 0.5  # a ratio of sub-pixel flow says little
        out[name] = {
            "pixels": int(mask.sum()),
            "epe_px": float(np.median(np.linalg.norm(e - t, axis=1))),
            "ratio": float(np.median(np.linalg.norm(e[moving], axis=1) / tm[moving])) if moving.sum() >= 50 else float("nan"),
            "true_px": float(np.median(tm)),
            "grad": float(np.median(feats["grad"][mask])),
            "texture": float(np.std(feats["lap"][mask])),
            "brightness": float(np.mean(prev[mask])),
            "saturated_pct": 100.0 * float(np.mean((prev[mask] <= SATURATED[0]) | (prev[mask] >= SATURATED[1]))),
        }
    return out


def clip_rows(label: str, seq: kitti.KittiSequence, *, depth_dir: pathlib.Path | None, step: int, equalize: float = 0.0,
              tilt: bool = False) -> list[dict[str, Any]]:
    """Medians over the pairs of one clip (every ``step``-th pair), one row per region; ``tilt``: a
    real clip's plane under its camera's :func:`travel_tilt`."""
    frames = [kitti.read_image(p) for p in seq.images]
    motions = geometry.relative_motions(seq.poses)
    angle = travel_tilt(seq.poses) if tilt and depth_dir is None else 0.0
    per: dict[str, list[dict[str, float]]] = {}
    for i in range(0, len(frames) - 1, step):
        depth = None if depth_dir is None else np.load(depth_dir / f"{i:06d}.npy")
        for region, fig in pair_rows(seq.intrinsics, frames[i], frames[i + 1], motions[i], depth, equalize, angle).items():
            per.setdefault(region, []).append(fig)
    rows = []
    for region, figs in per.items():
        row: dict[str, Any] = {"clip": label, "region": region, "pairs": len(figs), "tilt_deg": float(np.degrees(angle))}
        for key in figs[0]:
            row[key] = float(np.nanmedian([f[key] for f in figs]))
        rows.append(row)
    return rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    cv2.setNumThreads(1)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="vocal-real-gap-") as tmp:
        for name in args.sequences:
            real = kitti.open_sequence(args.kitti, name)
            rows += clip_rows(f"{name} real", real, depth_dir=None, step=args.step, equalize=args.equalize, tilt=args.tilt)
            print(f"{name} real done", flush=True)
            h, w = kitti.read_image(real.images[0]).shape
            for world in args.worlds:
                root = pathlib.Path(tmp) / f"{name}-{world}"
                synthesize(root, [name], frames=None, poses=real.poses, seed=args.seed, size=(w, h), depth=True, progress=False, worlds=world)
                rendered = kitti.open_sequence(root, name)
                rows += clip_rows(f"{name} render {world}", rendered, depth_dir=root / "sequences" / name / "depth", step=args.step, equalize=args.equalize)
                print(f"{name} render {world} done", flush=True)
    config = {"kitti": str(args.kitti), "sequences": args.sequences, "worlds": args.worlds, "step": args.step, "seed": args.seed, "equalize": args.equalize,
              "tilt": args.tilt}
    return {"config": config, "rows": rows}


COLUMNS = [
    ("clip", "clip", "s"), ("region", "region", "s"), ("pairs", "pairs", "d"), ("tilt_deg", "tilt deg", ".2f"), ("epe_px", "EPE px", ".2f"), ("ratio", "|F|/|true|", ".2f"),
    ("true_px", "true px", ".1f"), ("grad", "gradient", ".1f"), ("texture", "texture", ".1f"), ("brightness", "brightness", ".0f"),
    ("saturated_pct", "saturated %", ".1f"),
]


def report(payload: dict[str, Any]) -> str:
    m = payload["machine"]
    return f"{m['cpu']} (commit {m.get('git_commit')})\n" + harness.format_table(payload["rows"], COLUMNS)


def options() -> argparse.ArgumentParser:
    p = harness.parser(__doc__)
    p.add_argument("--kitti", type=pathlib.Path, default=KITTI_REAL, help="KITTI-layout root of the real clips")
    p.add_argument("--sequences", nargs="+", default=["01", "06"])
    p.add_argument("--worlds", nargs="*", default=["street", "suburb"], help="families to render each clip's motion in (none: the real clips alone)")
    p.add_argument("--step", type=int, default=1, help="every STEP-th pair")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--equalize", type=float, default=0.0, help="CLAHE clip limit of both frames before Farneback (0: none; docs/conventions.md §3)")
    p.add_argument("--tilt", action="store_true", help="the real road's true flow under a camera looking below the direction of travel, as the ground truth says")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return harness.main(options(), run, report, argv, packages=("numpy", "opencv-python-headless"))


if __name__ == "__main__":
    main()
