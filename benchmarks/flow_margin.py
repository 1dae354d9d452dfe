"""Farneback on the centre window plus a margin, against Farneback on the whole frame.

``crop`` and ``crop_resize`` keep only the centre ``crop``×``crop`` window of the flow, so the
flow need only be computed on that window grown by a margin (docs/conventions.md §3). This
measures what the margin costs and what it changes:

- *agreement*: for each margin m, Farneback on the region (the centre window grown by m px on
  each side, clipped to the frame) and the same window of the full-frame flow: mean, 99th
  percentile and largest endpoint difference (px), the mean as a fraction of the window's mean
  |flow|, and the photometric residual of each flow (mean |I0(x) − I1(x + f(x))| over the
  window, bilinear, targets outside the frame left out) as a ratio margin / full frame: above 1
  the margin flow explains the next frame worse, near 1 it is different but no worse. On
  rendered 1241×376 drives of several world families and on the real KITTI clips of
  ``--kitti`` (when the folder exists). ``--aligns 1 8`` also tries the region's corners
  snapped outwards to multiples of 8 px of the frame (2^levels, the pyramid's coarsest step).
- *time*: milliseconds per pair of Farneback alone, one OpenCV thread (what a flow worker
  runs), for the full frame and each region of a 1241×376 frame; rounds interleave the
  margins so a shared machine's drift touches all of them alike; medians over rounds.
- *prepare*: pairs/s of ``vocal_jax.data.cache.prepare`` (read PNGs, flow, window, chunk files,
  assembly, manifest) on the same rendered 1241×376 frames, with config ``kitti``'s window
  (``crop`` 224) at the library's default margin and at a margin that covers the whole frame
  (the region is then the frame: the full-frame flow of before, bit for bit), each into a
  fresh cache, interleaved rounds, medians.

    python benchmarks/flow_margin.py --json benchmarks/results/flow_margin.json
    python benchmarks/flow_margin.py --only-prepare --rounds 5
    python benchmarks/flow_margin.py --smoke        # tiny sizes, well under a minute
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax import process  # noqa: E402
from vocal_jax.data import cache, kitti  # noqa: E402
from vocal_jax.flow import FLOW_MARGIN, FlowWindow, center_crop, farneback, pair_flow  # noqa: E402
from vocal_jax.synth.dataset import synthesize  # noqa: E402

PACKAGES = ("numpy", "opencv-python-headless")
KITTI_REAL = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-real"


def region(h: int, w: int, crop: int, margin: int, align: int = 1) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) of the centre ``crop`` window grown by ``margin``, clipped to the
    (h, w) frame; with ``align`` > 1 the corners are moved outwards to multiples of ``align``."""
    top, left = (h - crop) // 2, (w - crop) // 2
    r0, c0 = max(0, top - margin), max(0, left - margin)
    r1, c1 = min(h, top + crop + margin), min(w, left + crop + margin)
    if align > 1:
        r0, c0 = r0 - r0 % align, c0 - c0 % align
        r1, c1 = min(h, -(-r1 // align) * align), min(w, -(-c1 // align) * align)
    return r0, r1, c0, c1


def region_window(prev: np.ndarray, nxt: np.ndarray, crop: int, margin: int, align: int = 1) -> np.ndarray:
    """The centre ``crop`` window of Farneback on the region (the same pixels as ``center_crop``)."""
    h, w = prev.shape
    r0, r1, c0, c1 = region(h, w, crop, margin, align)
    f = farneback(np.ascontiguousarray(prev[r0:r1, c0:c1]), np.ascontiguousarray(nxt[r0:r1, c0:c1]))
    top, left = (h - crop) // 2 - r0, (w - crop) // 2 - c0
    return f[top : top + crop, left : left + crop]


def warp_residual(prev: np.ndarray, nxt: np.ndarray, win: np.ndarray, crop: int) -> float:
    """Mean |prev(x) − nxt(x + f(x))| (grey levels) over the window, targets inside the frame."""
    h, w = prev.shape
    top, left = (h - crop) // 2, (w - crop) // 2
    u, v = np.meshgrid(np.arange(left, left + crop, dtype=np.float32), np.arange(top, top + crop, dtype=np.float32))
    mx, my = u + win[..., 0], v + win[..., 1]
    warped = cv2.remap(nxt.astype(np.float32), mx, my, cv2.INTER_LINEAR)
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    diff = np.abs(prev[top : top + crop, left : left + crop].astype(np.float32) - warped)
    return float(diff[inside].mean())


def render(root: pathlib.Path, world: str, frames: int, size: tuple[int, int], seed: int) -> kitti.KittiSequence:
    synthesize(root, ["00"], frames=frames, seed=seed, size=size, progress=False, worlds=world)
    return kitti.open_sequence(root, "00")


def agreement(name: str, images: list[np.ndarray], crop: int, margins: Sequence[int], aligns: Sequence[int]) -> list[dict[str, Any]]:
    """Rows (drive, margin, align) of the window agreement over all consecutive pairs of ``images``."""
    pairs = list(zip(images, images[1:]))
    full = [np.array(center_crop(farneback(a, b), crop)) for a, b in pairs]
    mag = float(np.mean([np.linalg.norm(f, axis=-1).mean() for f in full]))
    full_res = [warp_residual(a, b, f, crop) for (a, b), f in zip(pairs, full)]
    h, w = images[0].shape
    rows = []
    for margin in margins:
        for align in aligns:
            errs, res = [], []
            for (a, b), f in zip(pairs, full):
                win = region_window(a, b, crop, margin, align)
                errs.append(np.linalg.norm(win - f, axis=-1))
                res.append(warp_residual(a, b, win, crop))
            e = np.stack(errs)
            r0, r1, c0, c1 = region(h, w, crop, margin, align)
            rows.append({
                "drive": name, "frame": f"{w}x{h}", "pairs": len(pairs), "margin": margin, "align": align,
                "region": f"{c1 - c0}x{r1 - r0}", "mean_flow_px": mag, "max_flow_px": float(max(np.linalg.norm(f, axis=-1).max() for f in full)),
                "mean_diff_px": float(e.mean()), "rel_mean_diff": float(e.mean() / mag), "p99_diff_px": float(np.percentile(e, 99)),
                "max_diff_px": float(e.max()), "residual_full": float(np.mean(full_res)), "residual_ratio": float(np.mean(res) / np.mean(full_res)),
            })
    return rows


def timing(images: list[np.ndarray], crop: int, margins: Sequence[int], aligns: Sequence[int], rounds: int) -> list[dict[str, Any]]:
    """ms per pair of Farneback on the full frame (margin None) and on each region."""
    pairs = list(zip(images, images[1:]))
    h, w = images[0].shape
    cases: list[tuple[int | None, int]] = [(None, 1)] + [(m, a) for m in margins for a in aligns]

    def run(case: tuple[int | None, int]) -> Any:
        margin, align = case
        if margin is None:
            return [farneback(a, b) for a, b in pairs]
        return [region_window(a, b, crop, margin, align) for a, b in pairs]

    times: dict[tuple[int | None, int], list[float]] = {c: [] for c in cases}
    for c in cases:  # warm-up
        run(c)
    for k in range(rounds):
        for c in cases if k % 2 == 0 else cases[::-1]:
            times[c].append(harness.time_call(lambda: run(c), repeats=1, warmup=0).median_s / len(pairs))
    base = statistics.median(times[(None, 1)])
    rows = []
    for (margin, align), ts in times.items():
        if margin is None:
            r = f"{w}x{h}"
        else:
            r0, r1, c0, c1 = region(h, w, crop, margin, align)
            r = f"{c1 - c0}x{r1 - r0}"
        t = statistics.median(ts)
        rows.append({"margin": "full" if margin is None else str(margin), "align": align, "region": r, "ms_per_pair": t * 1e3,
                     "ms_all": [x * 1e3 for x in ts], "speedup": base / t})
    return rows


def prepare_rates(root: pathlib.Path, sequences: Sequence[str], crop: int, workers: Sequence[int], rounds: int) -> list[dict[str, Any]]:
    """pairs/s of ``cache.prepare`` with the default margin and with the whole frame (before)."""
    pairs = sum(len(kitti.open_sequence(root, s)) - 1 for s in sequences)
    new = FlowWindow("crop", crop, crop)
    old = FlowWindow("crop", crop, crop, margin=1 << 16)  # the region is the frame: the full-frame flow
    cases = [(k, name, window) for k in workers for name, window in (("full frame (before)", old), (f"margin {new.margin} (after)", new))]
    times: dict[tuple[int, str], list[float]] = {(k, n): [] for k, n, _ in cases}
    for r in range(rounds):
        for k, name, window in cases if r % 2 == 0 else cases[::-1]:
            with tempfile.TemporaryDirectory(prefix="vocal-flow-margin-") as tmp:
                start = time.perf_counter()
                status = cache.prepare(root, tmp, sequences, window=window, workers=k, progress=False)
                times[(k, name)].append(time.perf_counter() - start)
            assert set(status.values()) == {"computed"}, status
    rows = []
    for k in workers:
        before = None
        for name in [n for kk, n, _ in cases if kk == k]:
            s = statistics.median(times[(k, name)])
            rate = pairs / s
            before = before or rate
            rows.append({"workers": k, "flow": name, "pairs": pairs, "seconds": s, "seconds_all": times[(k, name)], "pairs_per_s": rate, "speedup": rate / before})
    return rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    cv2.setNumThreads(1)  # as in a flow worker (vocal_jax.workers)
    width, height = (int(v) for v in args.size.split("x"))
    out: dict[str, Any] = {"config": {k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in vars(args).items() if k != "json"}}
    with tempfile.TemporaryDirectory(prefix="vocal-flow-margin-frames-") as tmp:
        drives: list[tuple[str, list[np.ndarray]]] = []
        for world in [] if args.only_prepare else args.worlds:
            seq = render(pathlib.Path(tmp) / world, world, args.frames, (width, height), args.seed)
            drives.append((f"rendered {world}", [kitti.read_image(p) for p in seq.images]))
        if args.kitti and args.kitti.is_dir() and not args.only_prepare:
            for name in args.kitti_sequences:
                seq = kitti.open_sequence(args.kitti, name)
                drives.append((f"KITTI {name}", [kitti.read_image(p) for p in seq.images[: args.kitti_pairs + 1]]))
        if drives:
            # The library's default (vocal_jax.flow.pair_flow) is this script's region at FLOW_MARGIN, align 8.
            a, b = drives[0][1][:2]
            lib = pair_flow(a, b, FlowWindow("crop", args.crop, args.crop))
            assert np.array_equal(lib, region_window(a, b, args.crop, FLOW_MARGIN, 8)), "library region differs from this script's"
            rows = []
            for name, images in drives:
                rows += agreement(name, images, args.crop, args.margins, args.aligns)
                print(f"agreement: {name} done", flush=True)
            out["agreement"] = rows
            out["timing"] = timing(drives[0][1][: args.time_pairs + 1], args.crop, args.margins, args.aligns, args.rounds)
            print("timing done", flush=True)
        if not args.no_prepare:
            root = pathlib.Path(tmp) / "prepare"
            names = [f"{k:02d}" for k in range(len(args.prepare_worlds))]
            synthesize(root, names, frames=args.prepare_frames, seed=args.seed, size=(width, height), progress=False,
                       worlds=dict(zip(names, args.prepare_worlds)))
            out["prepare"] = prepare_rates(root, names, args.crop, args.workers, args.rounds)
    out["machine"] = harness.machine_info(PACKAGES)
    return out


def summary_rows(payload: dict[str, Any], align: int = 1) -> list[dict[str, Any]]:
    """One row per margin: region, time, and the agreement of the rendered drives pooled
    (worst drive) and of each real clip."""
    timing = {(r["margin"], r["align"]): r for r in payload["timing"]}
    rows = []
    for margin in payload["config"]["margins"]:
        t = timing[(str(margin), align)]
        row = {"margin": margin, "region": t["region"], "ms": t["ms_per_pair"], "speedup": t["speedup"]}
        mine = [r for r in payload["agreement"] if r["margin"] == margin and r["align"] == align]
        rendered = [r for r in mine if r["drive"].startswith("rendered")]
        if rendered:
            row["syn_rel"] = max(r["rel_mean_diff"] for r in rendered)
            row["syn_max"] = max(r["max_diff_px"] for r in rendered)
            row["syn_res"] = max(r["residual_ratio"] for r in rendered)
        for r in mine:
            if r["drive"].startswith("KITTI"):
                key = r["drive"].split()[1]
                row[f"k{key}_rel"], row[f"k{key}_max"], row[f"k{key}_res"] = r["rel_mean_diff"], r["max_diff_px"], r["residual_ratio"]
        rows.append(row)
    return rows


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    if argv is None:  # from the command line: as vocal-jax runs (huge pages), like harness.main
        process.exec_with_huge_pages()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", nargs="+", default=["street", "downtown", "suburb", "parking", "countryside"])
    p.add_argument("--frames", type=int, default=20, help="frames per rendered drive")
    p.add_argument("--size", default="1241x376", help="rendered frame size WxH")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kitti", type=pathlib.Path, default=KITTI_REAL, help="KITTI-layout root of real frames (skipped when absent)")
    p.add_argument("--kitti-sequences", nargs="+", default=["01", "06"])
    p.add_argument("--kitti-pairs", type=int, default=50)
    p.add_argument("--crop", type=int, default=224)
    p.add_argument("--margins", type=int, nargs="+", default=[0, 8, 16, 32, 48, 64, 96, 128, 192])
    p.add_argument("--aligns", type=int, nargs="+", default=[1, 8], help="8: the library's (2^levels)")
    p.add_argument("--time-pairs", type=int, default=4, help="pairs per timed call")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--no-prepare", action="store_true")
    p.add_argument("--only-prepare", action="store_true", help="the prepare rates alone")
    p.add_argument("--prepare-worlds", nargs="+", default=["street", "downtown"], help="one rendered sequence per world")
    p.add_argument("--prepare-frames", type=int, default=41)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--smoke", action="store_true", help="tiny sizes: a check that the script runs")
    p.add_argument("--json", type=pathlib.Path)
    args = p.parse_args(argv)
    if args.smoke:
        args.worlds, args.frames, args.size, args.kitti_pairs, args.crop = ["street"], 4, "400x200", 3, 96
        args.margins, args.time_pairs, args.rounds, args.prepare_worlds, args.prepare_frames, args.workers = [0, 16], 2, 1, ["street"], 4, [1]
    payload = run(args)
    m = payload["machine"]
    print(f"{m['cpu']}, {m['cpu_cores_usable']} cores, load {m['load_average_1m']}")
    detail = [("drive", "drive", "s"), ("margin", "margin", "d"), ("align", "align", "d"), ("region", "region", "s"),
              ("mean_flow_px", "mean|f| px", ".2f"), ("mean_diff_px", "mean Δ px", ".2e"), ("rel_mean_diff", "mean Δ/|f|", ".1e"),
              ("p99_diff_px", "p99 Δ px", ".3f"), ("max_diff_px", "max Δ px", ".3f"), ("residual_ratio", "resid ratio", ".4f")]
    if "agreement" in payload:
        print(harness.format_table(payload["agreement"], detail))
        print()
        print(harness.format_table(payload["timing"], [("margin", "margin", "s"), ("align", "align", "d"), ("region", "region", "s"),
                                                       ("ms_per_pair", "ms/pair", ".1f"), ("speedup", "speed-up", ".2f")]))
    for align in args.aligns if "agreement" in payload else []:
        print(f"\nsummary, align {align} (rendered: the worst of the drives)")
        cols = [("margin", "margin", "d"), ("region", "region", "s"), ("ms", "ms/pair", ".1f"), ("speedup", "× full", ".2f"),
                ("syn_rel", "rendered Δ/|f|", ".1e"), ("syn_max", "rendered max px", ".3f"), ("syn_res", "rendered resid", ".4f")]
        for key in args.kitti_sequences:
            cols += [(f"k{key}_rel", f"KITTI {key} Δ/|f|", ".1e"), (f"k{key}_max", f"{key} max px", ".2f"), (f"k{key}_res", f"{key} resid", ".4f")]
        payload[f"summary_align{align}"] = harness.format_table(summary_rows(payload, align), cols)
        print(payload[f"summary_align{align}"])
    if "prepare" in payload:
        payload["prepare_table"] = harness.format_table(payload["prepare"], [("workers", "workers", "d"), ("flow", "flow", "s"), ("pairs", "pairs", "d"),
                                                                            ("pairs_per_s", "pairs/s", ".2f"), ("seconds", "seconds", ".2f"), ("speedup", "× before", ".2f")])
        print("\nvocal-jax prepare (cache.prepare), config kitti's window\n" + payload["prepare_table"])
    if args.json:
        harness.write_json(args.json, payload)
    return payload


if __name__ == "__main__":
    main()
