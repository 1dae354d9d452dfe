"""The flow cache: every consecutive pair's network-ready flow and its 6-DoF label, on disk.

Layout, one folder per sequence::

    CACHE/NN/manifest.json   parameters + source fingerprints + the byte sizes of the two
                             arrays; written last, so its presence means the folder was
                             complete (the sizes catch a file truncated since)
    CACHE/NN/flows.npy       (n−1, S, S, 2) float16, memory-mapped on load
    CACHE/NN/labels.npy      (n−1, 6) float64, in the order of docs/conventions.md §2: x, y, z, roll, pitch, yaw
    CACHE/NN/.work-<key>/    chunk files while a preparation is running
    CACHE/NN/classical.npz   the classical baseline's trajectory, kept by ``eval`` under a key
                             of its own (vocal_jax.baselines.classical_key)

Every file is written to a temporary name and renamed, so a run killed at any moment (even by
SIGKILL) leaves nothing that reads as valid; the next run keeps the finished chunks of the same
key and computes the rest. A changed Farneback parameter, window, or source file (size or
mtime of any image, the poses or the calibration) changes the key and forces a recompute.

Frames of a camera other than the one the model is trained for (``camera``) are resampled to
it before the flow (:func:`vocal_jax.flow.to_camera`, docs/conventions.md §3); the manifest
records both cameras.

The flow is computed on :mod:`vocal_jax.workers` processes, which exit with their parent.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np

from vocal_jax import atomic, geometry
from vocal_jax.data import kitti
from vocal_jax.flow import Camera, FarnebackParams, FlowWindow, needs_resampling, pair_flow, resampling_note, to_camera
from vocal_jax.progress import bar as progress_bar
from vocal_jax.workers import WorkerPool

CACHE_VERSION = 5  # 2: the manifest records the arrays' byte sizes; 3: flow on the window plus a margin
# (FlowWindow.margin, in the manifest's window), not on the whole frame (docs/conventions.md §3);
# 4: the manifest records the camera the frames were resampled to (or null); 5: Farneback gets
# every pyramid level on regions under 256 px a side (flow.farneback)
FLOW_DTYPE = np.float16
# Pairs per work item: large enough to amortise process hand-off, small enough that an
# interrupted run loses little and progress moves smoothly.
CHUNK_PAIRS = 32


class CacheError(RuntimeError):
    """The cache for a sequence is missing, incomplete or inconsistent."""


def _fingerprint(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


Resample = tuple[Camera, Camera]
"""(the frames' camera, the camera they are resampled to)."""


def sequence_camera(seq: kitti.KittiSequence, *, pitch: float = 0.0) -> Camera:
    """A sequence's camera: its ``calib.txt`` intrinsics, its first frame's size and the mount's
    ``pitch`` (rad below the direction of travel, which ``calib.txt`` does not hold)."""
    return Camera.from_matrix(seq.intrinsics, kitti.read_image(seq.images[0]).shape[::-1], pitch=pitch)


def build_manifest(seq: kitti.KittiSequence, window: FlowWindow, params: FarnebackParams, resample: Resample | None = None) -> dict:
    """The manifest that a cache of ``seq`` made with these settings must carry."""
    base = kitti.split_skip(seq.name)[0]  # NN@K reads NN's files
    seq_dir = seq.root / "sequences" / base
    return {
        "version": CACHE_VERSION,
        "sequence": seq.name,
        "pairs": len(seq) - 1,
        "dtype": np.dtype(FLOW_DTYPE).name,
        "farneback": dataclasses.asdict(params),
        "window": dataclasses.asdict(window),
        "camera": None if resample is None else {"from": dataclasses.asdict(resample[0]), "to": dataclasses.asdict(resample[1])},
        "sources": {
            "images": [_fingerprint(p) for p in seq.images],
            "poses": _fingerprint(seq.root / "poses" / f"{base}.txt"),
            "calib": _fingerprint(seq_dir / "calib.txt"),
        },
    }


def _key(manifest: dict) -> str:
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()[:16]


ARRAYS = ("flows.npy", "labels.npy")


def _damaged(folder: Path, stored: dict) -> str | None:
    """Why the arrays in ``folder`` are not the ones the manifest recorded, or None."""
    sizes = stored.get("files", {})
    for name in ARRAYS:
        try:
            size = (folder / name).stat().st_size
        except OSError:
            return f"{folder / name} is missing"
        if name not in sizes:
            return f"{folder / 'manifest.json'} records no size for {name}"
        if size != sizes[name]:
            return f"{folder / name} has {size} bytes, the manifest records {sizes[name]} (truncated or replaced)"
    return None


def is_current(cache_dir: Path, manifest: dict) -> bool:
    """True when ``cache_dir/NN`` holds a complete, undamaged cache made from exactly this manifest."""
    folder = Path(cache_dir) / manifest["sequence"]
    try:
        stored = json.loads((folder / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return {k: v for k, v in stored.items() if k != "files"} == manifest and _damaged(folder, stored) is None


def _chunks(n_pairs: int, chunk: int) -> list[tuple[int, int]]:
    return [(s, min(s + chunk, n_pairs)) for s in range(0, n_pairs, chunk)]


def _compute_chunk(images: Sequence[str], window: FlowWindow, params: FarnebackParams, out: str, resample: Resample | None = None) -> int:
    """Worker: flows of pairs (images[k], images[k+1]) into ``out`` (atomic). Returns pairs done."""

    def as_model_sees(frame: np.ndarray) -> np.ndarray:
        return frame if resample is None else to_camera(frame, *resample)

    first = kitti.read_image(images[0])
    prev = as_model_sees(first)
    flows = np.empty((len(images) - 1, *window.shape, 2), FLOW_DTYPE)
    for k, path in enumerate(images[1:]):
        frame = kitti.read_image(path)
        if frame.shape != first.shape:
            size, expected = "×".join(map(str, frame.shape[::-1])), "×".join(map(str, first.shape[::-1]))
            raise kitti.KittiFormatError(f"{path}: frame size {size} differs from {images[0]}'s {expected}")
        nxt = as_model_sees(frame)
        flows[k] = pair_flow(prev, nxt, window, params)
        prev = nxt
    atomic.save_npy(out, flows)
    return len(flows)


def prepare(
    data_root: str | os.PathLike,
    cache_dir: str | os.PathLike,
    sequences: Sequence[str],
    *,
    window: FlowWindow = FlowWindow(),
    params: FarnebackParams = FarnebackParams(),
    workers: int | WorkerPool = 1,
    chunk: int = CHUNK_PAIRS,
    progress: bool = True,
    camera: Camera | None = None,
    pitch: float = 0.0,
) -> dict[str, str]:
    """Compute (or reuse) the flow cache of ``sequences``.

    All sequences are validated (:func:`vocal_jax.data.kitti.open_sequence`, and the window
    against the first frame's size) before any flow is computed, so a bad file or setting
    fails in seconds, not after an hour. A cache whose arrays were truncated or replaced
    since (their sizes disagree with the manifest) is computed again.

    Args:
      data_root: KITTI-layout root.
      cache_dir: where the cache lives.
      sequences: names such as ``["00", "02"]``.
      window: the network window (crop / resize) (docs/conventions.md §3).
      params: the Farneback settings.
      workers: worker processes (1 computes in this process), or a pool to share.
      chunk: pairs per work item.
      progress: show a progress bar.
      camera: the camera the model is trained for; a sequence whose window sees other rays
        (:func:`vocal_jax.flow.needs_resampling`) is resampled to it, saying so in one line.
        None: every sequence as it is.
      pitch: radians the sequences' camera looks below the direction of travel, relative to
        ``camera``'s (:attr:`vocal_jax.flow.Camera.pitch`): their frames are turned to the
        model's mount too. Needs ``camera``.

    Returns:
      ``{name: "cached" | "computed"}``.
    """
    data_root, cache_dir = Path(data_root), Path(cache_dir)
    if pitch and camera is None:
        raise ValueError("a camera pitch is relative to the model's camera: prepare needs camera= with pitch=")
    opened = [kitti.open_sequence(data_root, name) for name in sequences]
    resamples: list[Resample | None] = []
    for seq in opened:
        source = sequence_camera(seq, pitch=pitch + (camera.pitch if camera is not None else 0.0))
        size = (source.width, source.height)
        resamples.append((source, camera) if camera is not None and needs_resampling(source, camera, window) else None)
        window.check_frames(size if resamples[-1] is None else (camera.width, camera.height), str(seq.images[0]))
    manifests = [build_manifest(seq, window, params, r) for seq, r in zip(opened, resamples)]
    for seq, r in zip(opened, resamples):
        if r is not None:
            print(f"vocal-jax: note: {resampling_note(seq.name, *r)}", file=sys.stderr)
    status = {seq.name: "cached" for seq, m in zip(opened, manifests) if is_current(cache_dir, m)}
    todo = [(seq, m, r) for seq, m, r in zip(opened, manifests, resamples) if seq.name not in status]
    jobs = []  # (sequence, chunk index, image paths, output path)
    for seq, manifest, resample in todo:
        seq_cache = cache_dir / seq.name
        work = seq_cache / f".work-{_key(manifest)}"
        if (seq_cache / "manifest.json").exists():
            _say_why_stale(seq_cache, manifest)
            (seq_cache / "manifest.json").unlink()  # stale: it must not vouch for what follows
        for stale in seq_cache.glob(".work-*"):
            if stale != work:
                shutil.rmtree(stale)
        try:
            work.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # before any flow is computed
            raise CacheError(f"{seq_cache}: cannot write the flow cache ({e.strerror or e})") from None
        for c, (start, stop) in enumerate(_chunks(len(seq) - 1, chunk)):
            out = work / f"chunk_{c:06d}.npy"
            if not out.exists():
                jobs.append((seq.name, [str(p) for p in seq.images[start : stop + 1]], str(out), resample))
    total = sum(len(seq) - 1 for seq, _, _ in todo)
    done_already = total - sum(len(images) - 1 for _, images, _, _ in jobs)
    with progress_bar(total=total, initial=done_already, unit="pair", desc="flow", enabled=progress and bool(total)) as bar:
        calls = [partial(_compute_chunk, images, window, params, out, resample) for _, images, out, resample in jobs]
        with contextlib.nullcontext(workers) if isinstance(workers, WorkerPool) else WorkerPool(workers) as pool:
            for pairs in pool.unordered(calls):
                bar.update(pairs)
    for seq, manifest, _ in todo:
        _assemble(seq, manifest, cache_dir / seq.name, chunk)
        status[seq.name] = "computed"
    return {name: status[name] for name in sequences}


def _window_text(window: dict) -> str:
    settings = f", contrast equalised (CLAHE clip {window['equalize']:g})" if window.get("equalize") else ""
    settings += f", Farneback at 1/{window['scale']} resolution" if window.get("scale", 1) != 1 else ""
    if window["mode"] == "resize":
        return f"whole frame resized to {window['size']}×{window['size']}{settings}"
    # Caches before version 3 have no margin: their flow was computed on the whole frame.
    context = (f"flow on the crop + {window['margin']} px" if "margin" in window else "flow on the whole frame") + settings
    # (an old manifest's window has no rows below: the square)
    cut = FlowWindow(window["mode"], window["crop"], window["size"], below=window.get("below", 0))
    crop = f"centre {cut.describe()} crop" if not cut.below else f"{cut.describe()} window"
    if cut.mode == "crop":
        return f"{crop}, {context}"
    rows, cols = cut.shape
    return f"{crop} resized to {cols}×{rows}, {context}"


def _say_why_stale(seq_cache: Path, manifest: dict) -> None:
    """One line on stderr when a cache of another window is about to be recomputed (minutes)."""
    try:
        old = json.loads((seq_cache / "manifest.json").read_text()).get("window")
    except (OSError, json.JSONDecodeError):
        return
    if old and old != manifest["window"]:
        was, now = _window_text(old), _window_text(manifest["window"])
        # The same window in words: an older manifest that lacks a setting added since.
        why = f"another window ({was})" if was != now else "this window, recorded by an older vocal-jax without every setting of today's"
        print(f"vocal-jax: note: {seq_cache} holds the flow of {why}; computing the {now} this run needs", file=sys.stderr)


def _assemble(seq: kitti.KittiSequence, manifest: dict, seq_cache: Path, chunk: int) -> None:
    work = seq_cache / f".work-{_key(manifest)}"
    n_pairs = len(seq) - 1
    shape = FlowWindow(**manifest["window"]).shape
    with atomic.replacing(seq_cache / "flows.npy", ".npy") as tmp:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=FLOW_DTYPE, shape=(n_pairs, *shape, 2))
        for c, (start, stop) in enumerate(_chunks(n_pairs, chunk)):
            out[start:stop] = np.load(work / f"chunk_{c:06d}.npy")
        out.flush()
        del out
    atomic.save_npy(seq_cache / "labels.npy", geometry.relative_6dof(seq.poses))
    files = {name: (seq_cache / name).stat().st_size for name in ARRAYS}
    # Written last: its presence vouches for the two arrays.
    atomic.write_text(seq_cache / "manifest.json", json.dumps({**manifest, "files": files}, sort_keys=True))
    shutil.rmtree(work)


def read_manifest(cache_dir: str | os.PathLike, name: str) -> dict:
    """The manifest of a complete sequence cache; :class:`CacheError` when there is none."""
    path = Path(cache_dir) / name / "manifest.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path}: no complete flow cache for sequence {name} (run `vocal-jax prepare`)") from None
    except json.JSONDecodeError as e:
        raise CacheError(f"{path}: unreadable manifest ({e})") from None


def load_sequence(cache_dir: str | os.PathLike, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A prepared sequence.

    Returns:
      ``(flows, labels)``: flows (n−1, S, S, 2) float16, memory-mapped read-only; labels
      (n−1, 6) float64 in the order of docs/conventions.md §2.

    Raises:
      CacheError: when the sequence has no complete cache, was made by another version, or
        its files are damaged (truncated, replaced) or disagree.
    """
    manifest = read_manifest(cache_dir, name)
    folder = Path(cache_dir) / name
    again = "run `vocal-jax prepare` (or train) again to recompute it"
    if manifest.get("version") != CACHE_VERSION:
        raise CacheError(f"{folder}: flow cache of format {manifest.get('version')}, this version reads {CACHE_VERSION}; {again}")
    problem = _damaged(folder, manifest)
    if problem:
        raise CacheError(f"{problem}; {again}")
    try:
        flows = np.load(folder / "flows.npy", mmap_mode="r")
        labels = np.load(folder / "labels.npy")
    except (OSError, ValueError, EOFError) as e:
        raise CacheError(f"{folder}: damaged flow cache ({type(e).__name__}: {e}); {again}") from None
    rows, cols = FlowWindow(**manifest["window"]).shape
    if flows.shape != (manifest["pairs"], rows, cols, 2) or labels.shape != (manifest["pairs"], 6):
        raise CacheError(f"{folder}: flows {flows.shape} / labels {labels.shape} disagree with the manifest ({manifest['pairs']} pairs of {cols}×{rows})")
    return flows, labels
