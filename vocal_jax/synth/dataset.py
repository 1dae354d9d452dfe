"""Synthetic KITTI-layout sequences (``vocal-jax synth``).

:func:`synthesize` writes, per sequence, ``ROOT/sequences/NN/image_0/000000.png …`` (8-bit
grey), ``calib.txt`` (KITTI-like intrinsics), ``times.txt`` (10 Hz), ``world.json`` (the
family, seed and camera it was made with) and ``ROOT/poses/NN.txt``: the layout that
:mod:`vocal_jax.data.kitti` reads. Each sequence follows a seeded car-like drive
(:func:`vocal_jax.synth.paths.car_path`) or replays a given trajectory exactly, through a world
of its family built around its whole path (:func:`vocal_jax.synth.scene.build_world`), with
the family's traffic (:mod:`vocal_jax.synth.traffic`) and camera
(:mod:`vocal_jax.synth.camera`), drawn by :func:`vocal_jax.synth.render.render`. Every file is
written to a temporary name and renamed, so a killed run never leaves a truncated PNG that
reads as valid.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import zlib
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from vocal_jax import atomic
from vocal_jax.data import kitti
from vocal_jax.synth import camera, traffic
from vocal_jax.synth.camera import CameraEffects
from vocal_jax.synth.paths import DRIVES, car_path
from vocal_jax.synth.raster import check_window
from vocal_jax.synth.render import Polygons, render
from vocal_jax.synth.road import Road, check_poses, road
from vocal_jax.synth.scene import build_world
from vocal_jax.synth.worlds import Family, family
from vocal_jax.progress import bar as progress_bar
from vocal_jax.workers import WorkerPool

# The camera effects draw from their own stream of the sequence's seed: the world and the path
# are the same with and without them.
EFFECTS_STREAM = 0xCA3
KITTI_SIZE = (1241, 376)
"""KITTI odometry's image size (width, height)."""
KITTI_FOCAL, KITTI_CX, KITTI_CY = 718.856, 607.1928, 185.2157
"""KITTI odometry's grey camera intrinsics (sequences 00–02), in pixels at ``KITTI_SIZE``."""
Window = tuple[int, int, int, int]
"""(left, top, width, height) of a frame, in pixels."""


def centred_window(size: tuple[int, int], crop: int, region: tuple[int, int, int, int], step: int) -> Window | None:
    """The window a training drive is rendered as: the flow's ``region`` of the frame, grown so
    that the window's own centre crop is the frame's (docs/conventions.md §1).

    Per axis (n frame pixels, the centre crop starting at c0 = (n − crop) // 2 as
    :func:`vocal_jax.flow.center_crop` cuts it), the window starts at the region's start, moved
    back by ``step`` while needed, and is ``crop + 2·(c0 − start)`` px long (one more where that
    is what reaches the region's end), so that ``(length − crop) // 2 = c0 − start``; its start
    stays a multiple of ``step`` (the pyramid's grid) so that the region the flow computes on the
    window is the same pixels. An axis where no such window fits keeps the whole frame.

    Args:
      size: (width, height) of the full frame.
      crop: side of the centre crop.
      region: (top, bottom, left, right), the part of the frame the flow runs on.
      step: the grid the region's edges are snapped to.

    Returns:
      (left, top, width, height), or None where the window would be the whole frame.

    >>> centred_window((1241, 376), 224, (40, 336, 472, 768), 8)
    (472, 40, 296, 296)
    """
    top, bottom, left, right = region

    def axis(n: int, lo: int, hi: int) -> tuple[int, int]:
        c0 = (n - crop) // 2
        start = lo
        while 0 <= start <= c0:
            for length in (crop + 2 * (c0 - start), crop + 2 * (c0 - start) + 1):
                if start + length >= hi and start + length <= n:
                    return start, length
            start -= step
        return 0, n

    (x0, w), (y0, h) = axis(size[0], left, right), axis(size[1], top, bottom)
    return None if (x0, y0, w, h) == (0, 0, *size) else (x0, y0, w, h)


def kitti_intrinsics(size: tuple[int, int] = KITTI_SIZE) -> np.ndarray:
    """KITTI's intrinsics scaled to another image size (square pixels; fx = fy scale with width).

    Args:
      size: (width, height) in pixels.

    Returns:
      (3, 3) camera matrix.

    >>> kitti_intrinsics()[0].round(4).tolist()
    [718.856, 0.0, 607.1928]
    """
    width, height = size
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive (width, height); got {size}")
    s = width / KITTI_SIZE[0]
    return np.array([[KITTI_FOCAL * s, 0, KITTI_CX * s], [0, KITTI_FOCAL * s, KITTI_CY * height / KITTI_SIZE[1]], [0, 0, 1.0]])


def sequence_seed(seed: int, name: str) -> int:
    """The seed of sequence ``name`` within a run seeded ``seed`` (stable across runs).

    >>> sequence_seed(0, "00") == sequence_seed(0, "00") != sequence_seed(0, "01")
    True
    """
    return int(np.random.SeedSequence([seed, zlib.crc32(name.encode())]).generate_state(1)[0])


def synthesize(
    root: str | Path,
    sequences: Sequence[str],
    *,
    frames: int | None,
    seed: int,
    poses: np.ndarray | None = None,
    size: tuple[int, int] = KITTI_SIZE,
    depth: bool = False,
    progress: bool = True,
    overwrite: bool = False,
    worlds: str | Mapping[str, str] = "street",
    drives: str = "random",
    effects: CameraEffects | None = None,
    windows: Mapping[str, Window] | None = None,
) -> None:
    """Write synthetic sequences in the KITTI odometry layout.

    Each sequence gets its own car-like path and world, both seeded by
    :func:`sequence_seed` ``(seed, name)``. With ``poses``, only the first sequence is written
    and it follows those poses exactly (its ``poses/NN.txt`` is the input).

    Args:
      root: dataset root; writes ``sequences/NN/{image_0/*.png, calib.txt, times.txt,
        world.json}`` and ``poses/NN.txt``, plus ``sequences/NN/depth/*.npy`` (float32 metres,
        inf on the sky) with ``depth``. Frames left from an earlier, longer run of a sequence
        are removed.
      sequences: sequence names, e.g. ``["00", "01"]``.
      frames: frames per generated sequence; with ``poses``, None replays all poses and a
        number keeps only the first ``frames``.
      seed: the run's seed.
      poses: (n, 4, 4) world-from-camera poses to replay, or None.
      size: (width, height); the intrinsics are KITTI's scaled to it (:func:`kitti_intrinsics`).
      depth: also write depth maps.
      progress: show a progress bar.
      overwrite: replace sequences that exist already (otherwise they are refused, before
        anything is written).
      worlds: the world family of every sequence (a name of
        :data:`vocal_jax.synth.worlds.FAMILIES`), or a mapping from sequence name to family
        (unlisted sequences: ``street``).
      drives: the motion prior of the generated drives (:data:`vocal_jax.synth.paths.DRIVES`):
        ``random`` or ``kitti`` (speeds as in KITTI's training sequences).
      effects: the camera (:class:`vocal_jax.synth.camera.CameraEffects`), seeded per
        sequence; None: each family's own camera (``street``'s is ideal).
      windows: sequence name → (left, top, width, height): that sequence's frames (and depth)
        are only this window of the full frames, bit for bit (every camera effect computed in
        the full frame); its ``calib.txt`` has the principal point moved by (−left, −top) and
        its ``world.json`` records the window (docs/conventions.md §1). Unlisted: full frames.

    Raises:
      OverwriteError: a sequence exists already and ``overwrite`` is False.
      ValueError: bad names, frame counts, poses or families.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     synthesize(d, ["00"], frames=2, seed=0, size=(96, 32), progress=False)
    ...     sorted(p.name for p in (Path(d) / "sequences" / "00" / "image_0").iterdir())
    ['000000.png', '000001.png']
    """
    names = list(sequences) or ["00"]
    for name in names:
        if not name or Path(name).name != name or name in (".", ".."):
            raise ValueError(f"sequence names must be plain folder names like '00'; got {name!r}")
    if (frames is None and poses is None) or (frames is not None and frames < 1):
        raise ValueError(f"frames must be a positive number of frames per sequence; got {frames}")
    if poses is not None:
        poses = check_poses(poses)[:frames]
        names = names[:1]
    if drives not in DRIVES:
        raise ValueError(f"unknown drives {drives!r} (known: {', '.join(DRIVES)})")
    families = {name: family(worlds if isinstance(worlds, str) else worlds.get(name, "street")) for name in names}
    windows = {name: check_window(windows[name], size) for name in names if windows and windows.get(name) is not None}
    k = kitti_intrinsics(size)
    root = Path(root)
    existing = [name for name in names if _exists(root, name)]
    if existing and not overwrite:
        raise kitti.OverwriteError(
            f"{root}: sequence {', '.join(existing)} exists already ({root / 'sequences' / existing[0]}); "
            "pass --overwrite (overwrite=True) to replace it, or write to another --out"
        )
    for name in names:
        seq_seed, fam = sequence_seed(seed, name), families[name]
        cam = fam.camera if effects is None else effects
        path = poses if poses is not None else car_path(frames, seed=seq_seed, prior=DRIVES[drives])
        world = build_world(path, seed=seq_seed, family=fam)
        seq = root / "sequences" / name
        window = windows.get(name)
        kitti.write_calib(seq / "calib.txt", k if window is None else window_intrinsics(k, window))
        kitti.write_times(seq / "times.txt", len(path))
        kitti.write_poses(root / "poses" / f"{name}.txt", path)
        _remove_stale(seq, len(path))
        made = world_record(fam.name, "replayed" if poses is not None else drives, seed=seed, sequence_seed=seq_seed, camera=cam, size=size, frames=len(path), window=window)
        # Until the last frame is written, the record says so: a killed render never vouches for a mix of old and new frames.
        atomic.write_text(seq / "world.json", json.dumps({**made, "complete": False}, indent=1) + "\n")
        draw = Frames(world, path, k, size, family=fam, effects=cam, seed=seq_seed, window=window)
        for i in progress_bar(range(len(path)), desc=f"synth {name}", unit="frame", enabled=progress):
            image, z, _ = draw(i)
            kitti.write_image(seq / "image_0" / f"{i:06d}.png", image)
            if depth:
                atomic.save_npy(seq / "depth" / f"{i:06d}.npy", z)
        atomic.write_text(seq / "world.json", json.dumps({**made, "complete": True}, indent=1) + "\n")


def window_intrinsics(k: np.ndarray, window: Window) -> np.ndarray:
    """The camera matrix of a window (left, top, …) of a frame: the principal point moved by (−left, −top).

    >>> window_intrinsics(kitti_intrinsics(), (472, 40, 296, 296))[:2, 2].round(4).tolist()
    [135.1928, 145.2157]
    """
    out = np.array(k, dtype=np.float64, copy=True)
    out[0, 2] -= window[0]
    out[1, 2] -= window[1]
    return out


class Frames:
    """The frames of one sequence: the static world, its traffic, and the camera, frame by frame.

    ``Frames(...)(i)`` returns frame i: the (H, W) uint8 image, the (H, W) float32 depth (of
    the frame's own instant, before the lens) and the (H, W) bool mask of the pixels where a
    moving vehicle is nearest. Call it with increasing i: the exposure and noise streams are
    drawn in frame order. With ``window`` (left, top, width, height) each is that window of the
    full frame, bit for bit: only the window is rendered (with the lens, the distorted region it
    reads), the lens, vignetting and noise are the full frame's, cut.
    """

    def __init__(self, world: Polygons, poses: np.ndarray, k: np.ndarray, size: tuple[int, int], *, family: Family, effects: CameraEffects, seed: int,
                 window: Window | None = None):
        self.world, self.poses, self.k, self.size, self.effects = world, poses, k, size, effects
        self.window = None if window is None else check_window(window, size)
        self.road: Road = road(poses)
        self.vehicles = traffic.plan(self.road, family, seed=seed)
        self.rng = np.random.default_rng([seed, EFFECTS_STREAM])
        self.gain = camera.gains(effects, len(poses), self.rng)
        self.falloff = camera.vignetting(effects, size) if effects.vignette else None
        self.lens = camera.lens_maps(k, effects.distortion, size) if any(effects.distortion) else None
        # The part of the ideal frame that is rendered: the window, or the distorted region its lens reads.
        self.source = self.window if self.window is None or self.lens is None else camera.lens_source(self.lens, self.window, size)

    def instant(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ideal image, depth and moving-vehicle mask at fractional frame ``t`` (of ``source``)."""
        pose = camera.pose_at(self.poses, t) if t != int(t) else self.poses[int(t)]
        image, z = render(self.world, pose, self.k, self.size, window=self.source)
        moving = np.zeros(z.shape, bool)
        cars = traffic.layer(self.vehicles, self.road, t, self.world)
        if cars is not None:
            car_image, car_z = render(cars, pose, self.k, self.size, sky=False, window=self.source)
            moving = car_z < z
            image, z = np.where(moving, car_image, image), np.where(moving, car_z, z)
        return image, z, moving

    def __call__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        times = i + camera.shutter_samples(self.effects.shutter)
        shots = [self.instant(float(t)) for t in times]
        image, z, moving = shots[len(shots) // 2]
        if len(shots) > 1:
            image = np.clip(np.rint(np.mean([s[0].astype(np.float32) for s in shots], axis=0)), 0, 255).astype(np.uint8)
        if self.lens is not None:
            image = camera.through_lens(image, self.lens, window=self.window)
        if self.window is not None and self.source != self.window:
            left, top, w, h = self.window
            cut = np.s_[top - self.source[1] : top - self.source[1] + h, left - self.source[0] : left - self.source[0] + w]
            z, moving = z[cut], moving[cut]
        if self.effects.photometric:
            image = camera.apply(image, gain=self.gain[i], falloff=self.falloff, noise=self.effects.noise, rng=self.rng, window=self.window, size=self.size)
        return image, z, moving


RENDERER_VERSION = 7
"""Bumped whenever the frames that the same settings draw change, by the renderer's pixels or by
the drives' motion (2: textures sampled per pixel by cv2.remap, so a window is exact; 3: one
shutter render per 5 ms, was 2.5; 4: low-contrast ground, bright flat sky; 5: road markings;
6: asphalt of fine grain, a sixth of the 1/f contrast of renderer 3; 7: the random drives take
four ramps in ten manoeuvres, were two in eight)."""


def world_record(family: str, drives: str, *, seed: int, sequence_seed: int, camera: CameraEffects, size: tuple[int, int], frames: int,
                 window: Window | None = None) -> dict:
    """What ``world.json`` records of a rendered sequence: everything its pixels depend on.

    :func:`synthesize` writes it (with ``complete``) and :func:`is_rendered` compares it whole,
    so a sequence on disk is reused only when every setting that drew it is the one asked for.
    ``size`` is the full frame's; a windowed sequence (:func:`synthesize`'s ``windows``) also
    records its ``window`` [left, top, width, height] (a full-frame one has no such key).
    ``renderer`` is :data:`RENDERER_VERSION`: frames drawn by another renderer, or along other
    drives, are drawn again.
    """
    record = {"renderer": RENDERER_VERSION, "family": family, "drives": drives, "seed": seed, "sequence_seed": sequence_seed, "camera": dataclasses.asdict(camera), "size": list(size), "frames": frames}
    if window is not None:
        record["window"] = [int(v) for v in window]
    return json.loads(json.dumps(record))  # tuples as lists, as read back


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """How a config's synthetic sequences are drawn (``data.synthetic``).

    Attributes:
      frames: frames per sequence.
      size: (width, height) in pixels.
      seed: the run's seed (each sequence's own: :func:`sequence_seed`).
      worlds: sequence name → world family (unlisted: ``street``).
      drives: the motion prior (:data:`vocal_jax.synth.paths.DRIVES`).
      windows: sequence name → the (left, top, width, height) window of the frame it is
        rendered as (:func:`centred_window`; unlisted: full frames).
    """

    frames: int
    size: tuple[int, int]
    seed: int
    worlds: Mapping[str, str] = dataclasses.field(default_factory=dict)
    drives: str = "random"
    windows: Mapping[str, Window] = dataclasses.field(default_factory=dict)

    def cost(self, name: str) -> float:
        """A drive's relative rendering cost: its renders (frames × the shutter's instants) ×
        the share of the full frame it draws; the longest drives are started first."""
        width, height = self.size
        window = self.windows.get(name)
        share = 1.0 if window is None else window[2] * window[3] / (width * height)
        return self.frames * len(camera.shutter_samples(family(self.worlds.get(name, "street")).camera.shutter)) * share

    def record(self, name: str) -> dict:
        """The ``world.json`` a sequence drawn with these options carries (complete)."""
        fam = family(self.worlds.get(name, "street"))
        return {**world_record(fam.name, self.drives, seed=self.seed, sequence_seed=sequence_seed(self.seed, name), camera=fam.camera,
                               size=self.size, frames=self.frames, window=self.windows.get(name)), "complete": True}


def is_rendered(root: str | Path, name: str, options: RenderOptions) -> bool:
    """Whether ``ROOT/sequences/NN`` holds every frame of exactly the sequence ``options`` draw."""
    try:
        if len(kitti.open_sequence(root, name)) != options.frames:
            return False
    except kitti.KittiFormatError:
        return False
    return read_world(root, name) == options.record(name)


def ensure_rendered(root: str | Path, names: Sequence[str], options: RenderOptions, *, workers: int | WorkerPool = 1, progress: bool = True) -> list[str]:
    """Render the sequences of ``names`` (``NN@K``: NN) that are missing, incomplete or drawn otherwise.

    These are the project's own sequences in its own cache, so re-rendering them in place is
    intended. Each sequence is seeded on its own, so the frames are the same however many
    workers draw them. The costliest drives start first (:meth:`RenderOptions.cost`), so no
    worker is left drawing one long drive alone at the end; progress counts frames.

    Returns:
      The names rendered now.
    """
    root = Path(root)
    bases = list(dict.fromkeys(kitti.split_skip(n)[0] for n in names))
    missing = sorted((n for n in bases if not is_rendered(root, n, options)), key=options.cost, reverse=True)
    if not missing:
        return missing
    kwargs = dict(frames=options.frames, seed=options.seed, size=options.size, overwrite=True, worlds=dict(options.worlds), drives=options.drives, windows=dict(options.windows))
    if len(missing) == 1 or (not isinstance(workers, WorkerPool) and workers <= 1):
        synthesize(root, missing, progress=progress, **kwargs)
        return missing
    calls = [partial(synthesize, root, [name], progress=False, **kwargs) for name in missing]
    with contextlib.nullcontext(workers) if isinstance(workers, WorkerPool) else WorkerPool(workers) as pool, \
            progress_bar(total=len(calls) * options.frames, desc="synth", unit="frame", enabled=progress) as bar:
        for _ in pool.unordered(calls):
            bar.update(options.frames)
    return missing


def read_world(root: str | Path, name: str) -> dict | None:
    """What ``world.json`` says sequence ``name`` (``NN@K``: NN's) was made with (None: no such
    file, e.g. real data)."""
    path = Path(root) / "sequences" / kitti.split_skip(name)[0] / "world.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _exists(root: Path, name: str) -> bool:
    """Whether sequence ``name`` has anything under ``root`` (frames, calibration or poses)."""
    seq = root / "sequences" / name
    return (root / "poses" / f"{name}.txt").exists() or (seq.is_dir() and any(seq.iterdir())) or (seq.exists() and not seq.is_dir())


def _remove_stale(seq: Path, n: int) -> None:
    """Delete frames numbered n and above (left by an earlier, longer run)."""
    for folder, ext in ((seq / "image_0", ".png"), (seq / "depth", ".npy")):
        if folder.is_dir():
            for p in folder.iterdir():
                if p.suffix == ext and p.stem.isdigit() and int(p.stem) >= n:
                    p.unlink()
