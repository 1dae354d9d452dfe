"""How Farneback reads a real clip's road, band of rows by band of rows, against the ground plane.

The road under a KITTI camera is a plane 1.65 m below it; moved by the clip's ground-truth motion
it gives every road pixel's true flow (``real_gap.ground_depth``, ``geometry.rigid_flow``). For
every ``--every``-th pair this benchmark runs Farneback as a config runs it (on its window's
region, with its equalisation and scale) and reports, per band of rows below the principal point (columns cx ± 176,
the default window's width), the median over pairs of Farneback's length ÷ the plane's (ratios of
medians over the band), of each component apart (dx, dy), and the plane's median length in
pixels. It then fits the factor 1 / (1 + (m / h)²) of the flow's length m to the band ratios and
says how much of them it leaves unexplained: whether the road's shortfall follows how far the
road moves or where in the window it lies (benchmarks/RESULTS.md, "Real clips": "A road
shortfall that grows with the flow").

The clip is seen from the renders' level mount first (``heading_gap.turned_sequence``, as
``vocal-jax eval --camera-pitch`` sees it) by its own mount, which the ground truth gives
(``real_gap.travel_tilt``), unless ``--camera-pitch`` names one (0: as it is).

Run::

    python benchmarks/road_profile.py --sequence 01 --json benchmarks/results/road_profile_01.json
    python benchmarks/road_profile.py --sequence 06 --json benchmarks/results/road_profile_06.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
from collections.abc import Sequence

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import heading_gap  # noqa: E402
import real_gap  # noqa: E402

from vocal_jax import geometry  # noqa: E402
from vocal_jax.config import flow_window, load_config  # noqa: E402
from vocal_jax.data import kitti  # noqa: E402
from vocal_jax.flow import FarnebackParams, FlowWindow, region_flow  # noqa: E402

BANDS = ((25, 50), (50, 75), (75, 100), (100, 125), (125, 176))
HALF_WIDTH = 176


def fit_half_length(lengths: np.ndarray, ratios: np.ndarray) -> tuple[float, float]:
    """The h of 1 / (1 + (m / h)²) nearest ``ratios`` (least squares over a log grid of 5–500 px),
    and the root-mean-square ratio it leaves."""
    grid = np.geomspace(5.0, 500.0, 1000)
    err = ((1.0 / (1.0 + (lengths[None] / grid[:, None]) ** 2) - ratios[None]) ** 2).mean(axis=1)
    best = int(np.argmin(err))
    return float(grid[best]), float(np.sqrt(err[best]))


def framed_flow(a: np.ndarray, b: np.ndarray, window: FlowWindow, params: FarnebackParams) -> np.ndarray:
    """Farneback as ``eval`` runs it (:func:`vocal_jax.flow.region_flow`), in the frames' place:
    (H, W, 2) in frame pixels, NaN outside the region."""
    flow, (top, bottom, left, right) = region_flow(a, b, window, params)
    full = np.full((*a.shape, 2), np.nan)
    full[top:bottom, left:right] = flow
    return full


def profile(seq: kitti.KittiSequence, *, every: int, window: FlowWindow, params: FarnebackParams = FarnebackParams()) -> list[dict[str, float]]:
    """Per band of :data:`BANDS`: the medians over pairs of the length, dx and dy ratios, and the plane's length (px)."""
    k, motions = seq.intrinsics, geometry.relative_motions(seq.poses)
    first = kitti.read_image(seq.images[0])
    h, w = first.shape
    depth = real_gap.ground_depth(k, h, w)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    masks = [(v >= k[1, 2] + lo) & (v < k[1, 2] + hi) & (np.abs(u - k[0, 2]) <= HALF_WIDTH) & np.isfinite(depth) for lo, hi in BANDS]
    reads: list[list[tuple[float, float, float, float]]] = [[] for _ in BANDS]
    for i in range(0, len(seq.images) - 1, every):
        a, b = kitti.read_image(seq.images[i]), kitti.read_image(seq.images[i + 1])
        est = framed_flow(a, b, window, params)
        truth = geometry.rigid_flow(depth, motions[i], k)[0]
        for band, m in zip(reads, masks):
            t, e = truth[m], est[m]
            length = float(np.median(np.linalg.norm(t, axis=1)))
            band.append((float(np.median(np.linalg.norm(e, axis=1))) / length, float(np.median(e[:, 0]) / np.median(t[:, 0])),
                         float(np.median(e[:, 1]) / np.median(t[:, 1])), length))
    rows = []
    for (lo, hi), band in zip(BANDS, reads):
        r = np.median(np.asarray(band), axis=0)
        rows.append({"rows_below_cy": [lo, hi], "length_ratio": float(r[0]), "dx_ratio": float(r[1]), "dy_ratio": float(r[2]), "plane_px": float(r[3])})
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kitti", default=str(heading_gap.KITTI_REAL), help="KITTI-layout root of the real clips")
    ap.add_argument("--sequence", default="01")
    ap.add_argument("--camera-pitch", type=float, default=None, help="degrees the clip's camera looks below the renders' (default: from the ground truth)")
    ap.add_argument("--config", default=None, help="the config whose flow settings Farneback runs with (default: the built-in default)")
    ap.add_argument("--every", type=int, default=2, help="every N-th pair")
    ap.add_argument("--levels", type=int, default=FarnebackParams().levels, help="Farneback's pyramid levels (the paper's: 3)")
    ap.add_argument("--winsize", type=int, default=FarnebackParams().winsize, help="Farneback's averaging window (the paper's: 15)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    window = flow_window(load_config(args.config))
    seq = kitti.open_sequence(args.kitti, args.sequence)
    pitch = float(np.degrees(real_gap.travel_tilt(seq.poses))) if args.camera_pitch is None else args.camera_pitch
    with tempfile.TemporaryDirectory() as tmp:
        if pitch:
            seq = heading_gap.turned_sequence(seq, pitch, pathlib.Path(tmp) / "turned")
        params = FarnebackParams(levels=args.levels, winsize=args.winsize)
        rows = profile(seq, every=args.every, window=window, params=params)
    half, rms = fit_half_length(np.array([r["plane_px"] for r in rows]), np.array([r["length_ratio"] for r in rows]))
    print(f"{args.sequence} seen {pitch:.4f}° higher; Farneback (equalise {window.equalize}, scale {window.scale}, levels {args.levels}, "
          f"winsize {args.winsize}) against the ground plane, cx ± {HALF_WIDTH}:")
    print("rows below cy | length ratio | dx ratio | dy ratio | plane's flow px")
    for r in rows:
        print(f"{r['rows_below_cy'][0]}–{r['rows_below_cy'][1]} | {r['length_ratio']:.2f} | {r['dx_ratio']:.2f} | {r['dy_ratio']:.2f} | {r['plane_px']:.1f}")
    print(f"1 / (1 + (m / h)²) fitted: h = {half:.0f} px, {rms:.2f} of the ratio unexplained (rms)")
    if args.json:
        out = {"sequence": args.sequence, "camera_pitch_deg": pitch, "every": args.every, "equalize": window.equalize, "scale": window.scale,
               "levels": args.levels, "winsize": args.winsize,
               "bands": rows, "fit": {"half_length_px": half, "rms": rms}}
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
