"""``vocal-jax predict``: a trained run on any footage, written in the formats other tools read.

The one prediction path of the project: flow windows → fixed-size batches on all devices →
the six heads → metres and radians (the training split's label statistics) → relative poses
chained from the identity; with ``--mirror-average`` the heads also read each mirrored window,
and its motion, mirrored back, is averaged in (:func:`mirror_average`, docs/conventions.md §9);
with ``--median K`` each pair's motion is the median of the K pairs centred on it
(:func:`temporal_median`, §9).
``vocal-jax eval`` takes its flows from the cache and scores the
result (:mod:`vocal_jax.evaluate`); ``vocal-jax predict`` streams them from a KITTI sequence
(no poses needed), an image folder or a video (:mod:`vocal_jax.data.footage`) and writes, per
sequence, into ``OUT``:

- ``NN.txt``: KITTI poses, 12 numbers a line (row-major top 3×4 of T_w←c), the first the
  identity; what the devkit, kitti-odom-eval and evo's ``kitti`` reader take;
- ``NN.tum``: TUM, ``t tx ty tz qx qy qz qw`` a line (evo's ``tum`` reader);
- ``NN_motion.csv``: one row per pair, ``pair,x,y,z,roll,pitch,yaw`` (metres, radians;
  docs/conventions.md §2);
- ``NN_trajectory.png``: the path seen from above.

``--submission`` also writes ``OUT/submission.zip``: ``11.txt`` … ``21.txt`` at its root, the
layout the KITTI odometry server asks for. Every file is written to a temporary name and
renamed, so an interrupted run leaves no half file.
"""

from __future__ import annotations

import dataclasses
import io
import os
import sys
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np
from scipy.spatial.transform import Rotation

from vocal_jax import DOF_NAMES, atomic, geometry, lowering, plots
from vocal_jax.config import flow_window, read_run_config
from vocal_jax.data import footage as footage_lib
from vocal_jax.data import kitti
from vocal_jax.data.pipeline import Batch
from vocal_jax.flow import Camera, FlowWindow, needs_resampling, resampling_note
from vocal_jax.inference import Predict, make_predict, predict_rows
from vocal_jax.parallel import make_mesh
from vocal_jax.progress import bar as progress_bar
from vocal_jax.state import abstract_train_state, build_model
from vocal_jax.workers import WorkerPool
from vocal_jax.checkpoints import Meta, choose_step, make_manager, restore

KITTI_TEST_SEQUENCES = tuple(f"{i:02d}" for i in range(11, 22))
"""The sequences the KITTI odometry server scores (no public ground truth)."""


@dataclasses.dataclass
class LoadedRun:
    """A trained model ready to predict.

    Attributes:
      config: the run's resolved config (``RUN/config.json``).
      meta: the restored checkpoint's record (step, label statistics, the ranking's principal
        directions, the training frame size: :class:`vocal_jax.checkpoints.Meta`).
      variables: stacked ``{"params", "batch_stats"}``.
      predict: the jitted prediction program.
      mesh: the device mesh it runs on.
      mirror_average: each pair's motion is the mean of the model's on the window and, mirrored
        back, on its mirror (docs/conventions.md §9; off: the paper's prediction).
      median: each pair's motion is the median of the ``median`` pairs centred on it
        (:func:`temporal_median`, docs/conventions.md §9; 1: off, the paper's prediction).
    """

    config: ml_collections.ConfigDict
    meta: Meta
    variables: dict[str, Any]
    predict: Predict
    mesh: Any
    mirror_average: bool = False
    median: int = 1

    @property
    def step(self) -> int:
        """The restored checkpoint's step."""
        return self.meta.step

    @property
    def window(self) -> FlowWindow:
        """The flow window the model was trained on."""
        return flow_window(self.config)

    @property
    def batch_size(self) -> int:
        """The evaluation batch, rounded to a multiple of the devices."""
        devices = self.mesh.size
        return max(devices, (int(self.config.eval.batch_size) // devices) * devices)


def load_run(run_dir: str | Path, *, step: str | int = "best", mirror_average: bool = False, median: int = 1) -> LoadedRun:
    """Rebuild the model of ``RUN_DIR/config.json`` and restore a checkpoint's variables.

    Reads the run's config here, once. Nothing is written: a run being trained can be loaded.
    ``mirror_average``: predict with the mirror average; ``median``: the temporal median of
    that many pairs, an odd number (1: none; docs/conventions.md §9).
    """
    if isinstance(median, bool) or not isinstance(median, int) or median < 1 or median % 2 == 0:
        raise ValueError(f"the temporal median takes an odd number of pairs ≥ 1 (1: none); got {median!r}")
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: not a vocal-jax run folder (no config.json)")
    config = read_run_config(config_path)
    manager = make_manager(run_dir, keep=1, read_only=True)
    chosen = choose_step(manager, step)
    mesh = make_mesh()
    kernels = lowering.for_backend()
    model, _, tx = build_model(config, kernels)
    abstract = abstract_train_state(model, tx, input_size=flow_window(config).shape, mesh=mesh)
    state, _, meta = restore(manager, chosen, abstract)
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    return LoadedRun(config=config, meta=meta, variables=variables, predict=make_predict(mesh, model, kernels=kernels), mesh=mesh,
                     mirror_average=mirror_average, median=median)


def flow_batches(flows: Iterable[np.ndarray], batch_size: int) -> Iterator[tuple[Batch, int]]:
    """Flow windows in fixed-size batches ``({"flow": (B, S, S, 2)}, valid)``, the last padded."""
    chunk: list[np.ndarray] = []
    for flow in flows:
        chunk.append(flow)
        if len(chunk) == batch_size:
            yield {"flow": np.stack(chunk)}, batch_size
            chunk = []
    if chunk:
        valid = len(chunk)
        yield {"flow": np.stack(chunk + [chunk[-1]] * (batch_size - valid))}, valid


@dataclasses.dataclass
class Trajectory:
    """What the model says of one sequence.

    Attributes:
      motion: (n − 1, 6) relative motion per pair, metres and radians (docs/conventions.md §2).
      poses: (n, 4, 4) world-from-camera poses chained from the identity.
      rows: :func:`vocal_jax.inference.predict_rows`'s output (features kept only if asked).
    """

    motion: np.ndarray
    poses: np.ndarray
    rows: dict[str, np.ndarray]


def predict_trajectory(run: LoadedRun, batches: Iterable[tuple[Batch, int]], *, keep_features: bool = True,
                       rotation: np.ndarray | None = None) -> Trajectory:
    """Run the model over batches of flow windows and chain the motions into poses.

    Args:
      run: a loaded run.
      batches: ``(batch, valid)`` pairs: from the cache (:func:`vocal_jax.data.pipeline.eval_batches`)
        or streamed (:func:`flow_batches`).
      keep_features: keep the (6, n, D) features (the ranking needs them; streaming does not).
      rotation: (3, 3) from the footage camera's axes to the model camera's
        (:meth:`vocal_jax.flow.Camera.rotation_to`) where the frames were turned to the model's
        mount: the motions, read in the model camera's axes, are given back in the footage's.
    """
    rows = predict_rows(run.predict, run.variables, run.mesh, batches, mirror=run.mirror_average, keep_features=keep_features)
    if "predictions" not in rows:
        raise footage_lib.FootageError("no frame pairs to predict")
    motion = run.meta.labels.to_metric(rows["predictions"])
    if run.mirror_average:
        motion = mirror_average(motion, run.meta.labels.to_metric(rows["mirror_predictions"]))
    if run.median > 1:
        motion = temporal_median(motion, run.median)
    steps = geometry.se3_from_6dof(motion)
    if rotation is not None:
        steps = geometry.change_frame(steps, rotation)
        motion = geometry.sixdof_from_se3(steps)
    return Trajectory(motion=motion, poses=geometry.chain(steps), rows=rows)


def mirror_average(motion: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """The mean of each pair's motion and, mirrored back, of its mirrored window's (docs/conventions.md §9).

    Args:
      motion: (n, 6) the model's motion on the windows, metres and radians.
      mirrored: (n, 6) its motion on the mirrored windows (:func:`vocal_jax.data.augmentations.mirror_flow`).

    Returns:
      (n, 6): the mirror of a window gives the mirrored result, exactly.

    >>> mirror_average(np.array([[0.1, 0.0, 1.0, 0.0, 0.02, 0.0]]), np.array([[-0.3, 0.0, 1.2, 0.0, -0.04, 0.0]])).round(3).tolist()
    [[0.2, 0.0, 1.1, 0.0, 0.03, 0.0]]
    """
    return 0.5 * (np.asarray(motion) + geometry.mirror_6dof(np.asarray(mirrored)))


def temporal_median(motion: np.ndarray, pairs: int) -> np.ndarray:
    """Each pair's six numbers replaced by their medians over the ``pairs`` pairs centred on it
    (fewer at the ends, where the window is cut), docs/conventions.md §9.

    A car's motion changes little from one frame to the next, while Farneback fails for a few
    frames at a time (periodic facades, near posts): the median drops those pairs' readings.

    Args:
      motion: (n, 6) per-pair motion, metres and radians.
      pairs: an odd window length (1: ``motion`` unchanged).

    Returns:
      (n, 6).

    >>> z = np.array([1.0, 1.0, -1.0, 1.0, 1.0])[:, None] * np.ones((1, 6))
    >>> temporal_median(z, 3)[:, 0].tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0]
    """
    motion = np.asarray(motion, np.float64)
    half = pairs // 2
    if half == 0 or len(motion) == 0:
        return motion.copy()
    padded = np.pad(motion, ((half, half), (0, 0)), constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, pairs, axis=0)  # (n, 6, pairs)
    return np.nanmedian(windows, axis=-1)


# ---------------------------------------------------------------------------------------------
# Writers. Text is built in memory and written atomically (temporary name, then rename).


def tum_text(poses: np.ndarray, times: np.ndarray) -> str:
    """TUM lines ``t tx ty tz qx qy qz qw`` of (n, 4, 4) poses at (n,) times (s)."""
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w: TUM's order
    rows = np.concatenate([np.asarray(times, np.float64)[:, None], poses[:, :3, 3], quat], axis=1)
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in rows)


def motion_csv_text(motion: np.ndarray) -> str:
    """``pair,x,y,z,roll,pitch,yaw`` and one row per pair (pair k: frames k → k + 1)."""
    lines = ["pair," + ",".join(DOF_NAMES)]
    lines += [f"{k}," + ",".join(f"{v:.9e}" for v in row) for k, row in enumerate(motion)]
    return "\n".join(lines) + "\n"


def write_sequence(out: Path, name: str, trajectory: Trajectory, times: np.ndarray) -> list[Path]:
    """``OUT/NN.txt``, ``NN.tum``, ``NN_motion.csv`` and ``NN_trajectory.png`` of one sequence."""
    poses = trajectory.poses
    kitti.write_poses(out / f"{name}.txt", poses)
    written = [
        out / f"{name}.txt",
        atomic.write_bytes(out / f"{name}.tum", tum_text(poses, times).encode()),
        atomic.write_bytes(out / f"{name}_motion.csv", motion_csv_text(trajectory.motion).encode()),
    ]
    written.append(plots.trajectory(None, {"VOCAL": poses}, out / f"{name}_trajectory.png", title=name))
    return written


def write_submission(out: Path, names: list[str]) -> Path:
    """``OUT/submission.zip`` with ``NN.txt`` of the KITTI test sequences at its root."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name in names:
            z.write(out / f"{name}.txt", arcname=f"{name}.txt")
    return atomic.write_bytes(out / "submission.zip", buf.getvalue())


# ---------------------------------------------------------------------------------------------
# The command.


def footage_resample(run: LoadedRun, footage: footage_lib.Footage, resize: tuple[int, int] | None, pitch: float = 0.0) -> tuple[Camera, Camera] | None:
    """(the footage's camera after ``resize``, mounted ``pitch`` rad below the travel, the
    model's) when its frames must be resampled to the model's camera
    (:func:`vocal_jax.flow.needs_resampling`); None when they need not be or the footage's
    camera is unknown (a ``pitch`` then fails: it turns a known camera)."""
    if footage.camera is None:
        if pitch:
            raise footage_lib.FootageError(f"{footage.source}: --camera-pitch turns the footage's camera, which is unknown: give it (--calib, or --fx/--cx/--cy)")
        return None
    source = footage.camera if resize is None else footage.camera.scaled(resize)
    source = dataclasses.replace(source, pitch=run.meta.camera.pitch + pitch)
    return (source, run.meta.camera) if needs_resampling(source, run.meta.camera, run.window) else None


def check_frames(run: LoadedRun, footage: footage_lib.Footage, resize: tuple[int, int] | None, resample: tuple[Camera, Camera] | None = None) -> str | None:
    """Refuse frames the window cannot be cut from; a one-line note when their size is not the
    training size and their camera is unknown (frames resampled to the model's camera need none)."""
    width, height = (resample[1].width, resample[1].height) if resample else resize or footage.size
    trained = run.meta.frame_size
    run.window.check_frames((width, height), str(footage.source), hint=f"the model's; --resize {trained[0]}x{trained[1]} brings them to the training size")
    if trained != (width, height) and resize is None and footage.camera is None:
        return (
            f"{footage.source}: frames are {width}×{height}, the model was trained on {trained[0]}×{trained[1]} "
            f"(flow is in source pixels; --resize {trained[0]}x{trained[1]} brings them to the training size)"
        )
    return None


def predict_footage(
    run: LoadedRun,
    footage: footage_lib.Footage,
    out: str | os.PathLike,
    *,
    workers: int | WorkerPool = 1,
    resize: tuple[int, int] | None = None,
    pitch: float = 0.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Stream ``footage`` through the model and write its four outputs into ``out``.

    ``pitch``: radians the footage's camera looks below the direction of travel, relative to
    the model's camera (docs/conventions.md §3): its frames are turned to the model's mount and
    the motions written back in the footage camera's axes.

    Returns:
      ``{"name", "frames", "pairs", "length_m", "files"}``.
    """
    out = Path(out)
    resample = footage_resample(run, footage, resize, pitch)
    note = check_frames(run, footage, resize, resample)
    if note:
        print(f"vocal-jax: note: {note}", file=sys.stderr)
    if resample:
        print(f"vocal-jax: note: {resampling_note(str(footage.source), *resample)}", file=sys.stderr)
    stamps: list[float | None] = []
    pool_size = workers.workers if isinstance(workers, WorkerPool) else max(1, workers)
    # A batch of flow in flight beyond the one the model is running: the workers never wait for it.
    in_flight = run.batch_size + footage_lib.PAIRS_PER_WORKER * pool_size
    flows = footage_lib.stream_flows(footage, window=run.window, workers=workers, resize=resize, resample=resample, times=stamps, in_flight=in_flight)
    flows = progress_bar(flows, total=max(footage.count - 1, 0) or None, desc=f"predict {footage.name}", unit="frame", enabled=progress)
    rotation = resample[0].rotation_to(resample[1]) if resample and pitch else None
    trajectory = predict_trajectory(run, flow_batches(flows, run.batch_size), keep_features=False, rotation=rotation)
    if any(s is None for s in stamps):
        times = np.arange(len(stamps)) / footage.fps
    else:
        times = np.asarray(stamps, np.float64)
    files = write_sequence(out, footage.name, trajectory, times)
    steps = np.linalg.norm(np.diff(trajectory.poses[:, :3, 3], axis=0), axis=1)
    return {"name": footage.name, "frames": len(trajectory.poses), "pairs": len(trajectory.motion), "length_m": float(steps.sum()), "files": files}
