"""Synthetic KITTI-layout sequences (``vocal-jax synth``).

:func:`synthesize` writes, per sequence, ``ROOT/sequences/NN/image_0/000000.png …`` (8-bit
grey), ``calib.txt`` (KITTI-like intrinsics), ``times.txt`` (10 Hz) and ``ROOT/poses/NN.txt``:
the layout that :mod:`vocal_jax.data.kitti` reads. Each sequence follows a seeded car-like
drive (:func:`vocal_jax.data.paths.car_path`) or replays a given trajectory exactly, through a
street world built around its whole path (:func:`vocal_jax.data.scene.build_world`), drawn by
:func:`vocal_jax.data.render.render`. Every file is written to a temporary name and renamed, so
a killed run never leaves a truncated PNG that reads as valid.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vocal_jax.data import camera, kitti
from vocal_jax.data.camera import CameraEffects
from vocal_jax.data.paths import car_path
from vocal_jax.data.render import render
from vocal_jax.data.scene import build_world, check_poses
from vocal_jax.progress import bar as progress_bar

# The camera effects draw from their own stream of the sequence's seed: the world and the path
# are the same with and without them.
EFFECTS_STREAM = 0xCA3
KITTI_SIZE = (1241, 376)
"""KITTI odometry's image size (width, height)."""
KITTI_FOCAL, KITTI_CX, KITTI_CY = 718.856, 607.1928, 185.2157
"""KITTI odometry's grey camera intrinsics (sequences 00–02), in pixels at ``KITTI_SIZE``."""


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
    effects: CameraEffects = CameraEffects(),
) -> None:
    """Write synthetic sequences in the KITTI odometry layout.

    Each sequence gets its own car-like path and world, both seeded by
    :func:`sequence_seed` ``(seed, name)``. With ``poses``, only the first sequence is written
    and it follows those poses exactly (its ``poses/NN.txt`` is the input).

    Args:
      root: dataset root; writes ``sequences/NN/{image_0/*.png, calib.txt, times.txt}`` and
        ``poses/NN.txt``, plus ``sequences/NN/depth/*.npy`` (float32 metres, inf on the sky)
        with ``depth``. Frames left from an earlier, longer run of a sequence are removed.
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
      effects: the camera's exposure changes, vignetting and noise
        (:class:`vocal_jax.data.camera.CameraEffects`; default: none), seeded per sequence.

    Raises:
      OverwriteError: a sequence exists already and ``overwrite`` is False.
      ValueError: bad names, frame counts or poses.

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
    k = kitti_intrinsics(size)
    root = Path(root)
    existing = [name for name in names if _exists(root, name)]
    if existing and not overwrite:
        raise kitti.OverwriteError(
            f"{root}: sequence {', '.join(existing)} exists already ({root / 'sequences' / existing[0]}); "
            "pass --overwrite (overwrite=True) to replace it, or write to another --out"
        )
    for name in names:
        seq_seed = sequence_seed(seed, name)
        path = poses if poses is not None else car_path(frames, seed=seq_seed)
        world = build_world(path, seed=seq_seed)
        seq = root / "sequences" / name
        kitti.write_calib(seq / "calib.txt", k)
        kitti.write_times(seq / "times.txt", len(path))
        kitti.write_poses(root / "poses" / f"{name}.txt", path)
        _remove_stale(seq, len(path))
        rng = np.random.default_rng([seq_seed, EFFECTS_STREAM])
        gain = camera.gains(effects, len(path), rng)
        falloff = camera.vignetting(effects, size) if effects.vignette else None
        for i in progress_bar(range(len(path)), desc=f"synth {name}", unit="frame", enabled=progress):
            image, z = render(world, path[i], k, size)
            if effects.enabled:
                image = camera.apply(image, gain=gain[i], falloff=falloff, noise=effects.noise, rng=rng)
            kitti.write_image(seq / "image_0" / f"{i:06d}.png", image)
            if depth:
                _save_npy(seq / "depth" / f"{i:06d}.npy", z)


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


def _save_npy(path: Path, array: np.ndarray) -> None:
    """np.save through a temporary file and a rename, so a crash never leaves a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, array)
    tmp.replace(path)
