"""`vocal-jax predict` on each source, every output read back with evo's own readers, eval on a
foreign root holding one sequence, and each bad input as one line."""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from tests.conftest import TrainedRun, make_toy_sequence
from vocal_jax import DOF_NAMES, cli, geometry
from vocal_jax.data import kitti


@pytest.fixture(scope="module")
def run(session_trained_run: TrainedRun, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A copy of the session's trained run as on a machine without its data (its config's
    data.root and data.cache name folders that do not exist), and a foreign root holding a
    copy of one sequence (02)."""
    base = tmp_path_factory.mktemp("predict")
    shutil.copytree(session_trained_run.run, base / "run")
    config = json.loads((base / "run" / "config.json").read_text())
    config["data"]["root"], config["data"]["cache"] = str(base / "gone" / "data"), str(base / "gone" / "cache")
    (base / "run" / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    foreign = base / "foreign"
    shutil.copytree(session_trained_run.root / "sequences" / "02", foreign / "sequences" / "02")
    (foreign / "poses").mkdir()
    shutil.copy(session_trained_run.root / "poses" / "02.txt", foreign / "poses" / "02.txt")
    return base / "run", foreign


def _predict(run_dir: Path, *args: str) -> int:
    return cli.main(["predict", str(run_dir), "--no-progress", "--workers", "1", *args])


def _check_outputs(out: Path, name: str, pairs: int, times: np.ndarray) -> np.ndarray:
    """Every format read back (evo for KITTI and TUM) agrees with the motion CSV to 1e-9."""
    motion = np.loadtxt(out / f"{name}_motion.csv", delimiter=",", skiprows=1)
    assert (out / f"{name}_motion.csv").read_text().splitlines()[0] == "pair," + ",".join(DOF_NAMES)
    assert motion.shape == (pairs, 7) and np.array_equal(motion[:, 0], np.arange(pairs))
    expected = geometry.chain(geometry.se3_from_6dof(motion[:, 1:]))
    np.testing.assert_allclose(expected[0], np.eye(4), atol=1e-12)
    evo_kitti = file_interface.read_kitti_poses_file(out / f"{name}.txt")
    np.testing.assert_allclose(np.stack(evo_kitti.poses_se3), expected, atol=1e-9)
    tum = file_interface.read_tum_trajectory_file(out / f"{name}.tum")
    np.testing.assert_allclose(tum.timestamps, times, atol=1e-9)
    np.testing.assert_allclose(tum.positions_xyz, expected[:, :3, 3], atol=1e-9)
    # evo keeps quaternions as w, x, y, z; rotations compared as matrices (q and −q are one).
    rot = Rotation.from_quat(tum.orientations_quat_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(rot, expected[:, :3, :3], atol=1e-8)
    assert (out / f"{name}_trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return expected


def test_predict_a_kitti_sequence_without_poses_and_a_submission(run, tmp_path, capsys):
    run_dir, foreign = run
    root = tmp_path / "test_root"
    for name in ("11", "12"):
        make_toy_sequence(root, name, frames=7 + int(name) - 11, seed=int(name))
        (root / "poses" / f"{name}.txt").unlink()  # KITTI's test sequences have none
    kitti.write_times(root / "sequences" / "12" / "times.txt", 8, hz=20.0)
    out = tmp_path / "out"
    assert _predict(run_dir, "--data", str(root), "--sequences", "11", "12", "--out", str(out), "--submission") == 0
    _check_outputs(out, "11", 6, np.arange(7) / 10.0)
    _check_outputs(out, "12", 7, np.arange(8) / 20.0)  # its own times.txt
    with zipfile.ZipFile(out / "submission.zip") as z:
        assert sorted(z.namelist()) == ["11.txt", "12.txt"]
        assert z.read("11.txt") == (out / "11.txt").read_bytes()
    captured = capsys.readouterr()
    assert "missing here: 13, 14" in captured.err and "submission:" in captured.out
    assert not any(p.name.startswith(".") for p in out.iterdir()), "no temporary file left behind"


def test_predict_an_image_folder_and_a_video(run, tmp_path, capsys):
    run_dir, foreign = run
    frames = [kitti.read_image(p) for p in kitti.list_images(foreign / "sequences" / "02" / "image_0")[:24]]
    images = tmp_path / "frames"
    images.mkdir()
    for k, f in enumerate(frames):  # colour JPEGs: converted to grey
        cv2.imwrite(str(images / f"frame_{k:04d}.jpg"), cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    assert _predict(run_dir, "--images", str(images), "--out", str(tmp_path / "a"), "--fps", "5") == 0
    _check_outputs(tmp_path / "a", "frames", len(frames) - 1, np.arange(len(frames)) / 5.0)
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, frames[0].shape[::-1], False)
    for f in frames:
        writer.write(f)
    writer.release()
    assert _predict(run_dir, "--video", str(video), "--every", "2", "--out", str(tmp_path / "v")) == 0
    kept = len(frames[::2])
    _check_outputs(tmp_path / "v", "drive", kept - 1, np.arange(kept) * 0.2)  # the video's own timestamps
    assert "poses" in capsys.readouterr().out


def test_eval_on_a_foreign_root_holding_one_sequence(run, tmp_path):
    """The run's training data and cache are not there: eval reads the ranking's directions from
    the checkpoint, and writes its flow cache into its output folder, not the data root."""
    run_dir, foreign = run
    out = tmp_path / "eval"
    assert cli.main(["eval", str(run_dir), "--data", str(foreign), "--sequences", "02", "--out", str(out), "--no-progress", "--no-classical"]) == 0
    saved = json.loads((out / "metrics.json").read_text())
    assert set(saved["ranking"]["02"]) == set(DOF_NAMES)
    assert "stored in it" in (out / "report.md").read_text()
    assert (out / "flow_cache" / "02" / "manifest.json").is_file()
    assert sorted(p.name for p in foreign.iterdir()) == ["poses", "sequences"], "nothing written into the data root"
    gt = kitti.read_poses(foreign / "poses" / "02.txt")
    assert kitti.read_poses(out / "poses" / "02.txt").shape == gt.shape


def _bad_video(tmp_path: Path) -> list[str]:
    (tmp_path / "notavideo.avi").write_text("hello")
    return ["--video", str(tmp_path / "notavideo.avi")]


def _one_frame(tmp_path: Path) -> list[str]:
    (tmp_path / "one").mkdir()
    cv2.imwrite(str(tmp_path / "one" / "a.png"), np.zeros((120, 240), np.uint8))
    return ["--images", str(tmp_path / "one")]


def _mixed_sizes(tmp_path: Path) -> list[str]:
    (tmp_path / "mixed").mkdir()
    cv2.imwrite(str(tmp_path / "mixed" / "a.png"), np.zeros((120, 240), np.uint8))
    cv2.imwrite(str(tmp_path / "mixed" / "b.png"), np.zeros((120, 250), np.uint8))
    return ["--images", str(tmp_path / "mixed")]


def _empty(tmp_path: Path) -> list[str]:
    (tmp_path / "empty").mkdir()
    return ["--images", str(tmp_path / "empty")]


def _small(tmp_path: Path) -> list[str]:
    (tmp_path / "small").mkdir()
    for k in range(3):
        cv2.imwrite(str(tmp_path / "small" / f"{k}.png"), np.full((60, 80), 10 * k, np.uint8))
    return ["--images", str(tmp_path / "small")]


def _pitch_of_an_unknown_camera(tmp_path: Path) -> list[str]:
    (tmp_path / "pitched").mkdir()
    for k in range(3):
        cv2.imwrite(str(tmp_path / "pitched" / f"{k}.png"), np.full((200, 320), 10 * k, np.uint8))
    return ["--images", str(tmp_path / "pitched"), "--camera-pitch", "1.2"]


@pytest.mark.parametrize(
    "make, message",
    [
        (_empty, "no images"),
        (_pitch_of_an_unknown_camera, "--camera-pitch turns the footage's camera, which is unknown: give it (--calib, or --fx/--cx/--cy)"),
        (_bad_video, "OpenCV cannot read a frame"),
        (_one_frame, "1 frame(s); the flow needs at least two"),
        (_mixed_sizes, "frame size 250×120 differs from the first frame's 240×120"),
        (_small, "smaller than the 96×108 (12 rows below the centre square) flow window (the model's"),
    ],
)
def test_bad_footage_is_one_line(run, tmp_path, capsys, make, message):
    run_dir, _ = run
    out = tmp_path / "out"
    assert _predict(run_dir, *make(tmp_path), "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.startswith("vocal-jax: error: ") and message in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir()), "nothing partial in the output folder"


def test_a_run_folder_without_checkpoints_is_one_line(run, tmp_path, capsys):
    run_dir, foreign = run
    empty_run = tmp_path / "run"
    empty_run.mkdir()
    shutil.copy(run_dir / "config.json", empty_run / "config.json")
    assert _predict(empty_run, "--data", str(foreign), "--out", str(tmp_path / "out")) == 2
    assert "no checkpoints" in capsys.readouterr().err
    assert _predict(tmp_path / "nowhere", "--data", str(foreign), "--out", str(tmp_path / "out")) == 2
    assert "not a vocal-jax run folder" in capsys.readouterr().err


def test_a_run_that_lacks_a_key_of_todays_config_is_one_line(run, tmp_path, capsys):
    """A run trained before a key existed says which, and the value that makes it load, in one
    line (no AttributeError from deep in the model rebuild)."""
    run_dir, foreign = run
    old_run = tmp_path / "run"
    shutil.copytree(run_dir, old_run)
    recorded = json.loads((old_run / "config.json").read_text())
    del recorded["data"]["crop_below"]
    (old_run / "config.json").write_text(json.dumps(recorded))
    assert _predict(old_run, "--data", str(foreign), "--out", str(tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not record data.crop_below (default 0)" in err and "Traceback" not in err


_PEAK_RSS = """
import os, resource, sys
from vocal_jax import cli
code = cli.main(sys.argv[1:])
print("PEAK_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
sys.exit(code)
"""


def _peak_rss_kb(run_dir: Path, video: Path, out: Path) -> int:
    import subprocess
    import sys

    argv = ["predict", str(run_dir), "--video", str(video), "--out", str(out), "--no-progress", "--workers", "1"]
    done = subprocess.run([sys.executable, "-c", _PEAK_RSS, *argv], capture_output=True, text=True, timeout=600, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert done.returncode == 0, done.stderr[-2000:]
    return int(done.stdout.split("PEAK_KB")[-1].split()[0])


@pytest.mark.slow
def test_memory_does_not_grow_with_the_length_of_the_footage(run, tmp_path):
    """Peak RSS of predict on a 150- and a 1200-frame video: holding the frames would add ~90 MB."""
    run_dir, _ = run
    rng = np.random.default_rng(0)
    texture = (rng.random((480, 1600)) * 255).astype(np.uint8)
    lengths = (150, 1200)
    peaks = []
    for n in lengths:
        video = tmp_path / f"long_{n}.avi"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240), False)
        for k in range(n):
            writer.write(np.ascontiguousarray(texture[120:360, k % 1200 : k % 1200 + 320]))
        writer.release()
        peaks.append(_peak_rss_kb(run_dir, video, tmp_path / f"out_{n}"))
        assert len((tmp_path / f"out_{n}" / f"long_{n}_motion.csv").read_text().splitlines()) == n  # header + n − 1 pairs
    growth_mb = (peaks[1] - peaks[0]) / 1024
    frames_mb = (lengths[1] - lengths[0]) * 320 * 240 / 2**20
    assert growth_mb < 0.3 * frames_mb, f"peak RSS grew {growth_mb:.0f} MB from {lengths[0]} to {lengths[1]} frames ({peaks} kB)"


def test_frames_of_another_camera_are_resampled_to_the_models(run, tmp_path, capsys):
    """An image folder given its camera (`--fx`, `--cx`, `--cy`; docs/conventions.md §3): the
    model's own camera predicts as without it, silently; a camera with another focal length is
    resampled, saying so in one line, and predicts exactly what the frames resampled by hand
    (`flow.to_camera`) predict; the camera flags are refused with `--data`, as are `--fy`
    without `--fx`, in one line each."""
    from vocal_jax.flow import Camera, to_camera
    from vocal_jax.predict import load_run

    run_dir, foreign = run
    model = load_run(run_dir).meta.camera
    frames = [kitti.read_image(p) for p in kitti.list_images(foreign / "sequences" / "02" / "image_0")[:12]]
    assert frames[0].shape[::-1] == (model.width, model.height)
    images, by_hand = tmp_path / "frames", tmp_path / "by_hand"
    images.mkdir(), by_hand.mkdir()
    other = Camera(0.9 * model.fx, 0.9 * model.fy, model.cx + 3.0, model.cy - 2.0, model.width, model.height)
    for k, f in enumerate(frames):
        kitti.write_image(images / f"{k:04d}.png", f)
        kitti.write_image(by_hand / f"{k:04d}.png", to_camera(f, other, model))
    motion = lambda out, name: np.loadtxt(out / f"{name}_motion.csv", delimiter=",", skiprows=1)  # noqa: E731
    assert _predict(run_dir, "--images", str(images), "--out", str(tmp_path / "plain")) == 0
    own = ["--fx", str(model.fx), "--fy", str(model.fy), "--cx", str(model.cx), "--cy", str(model.cy)]
    capsys.readouterr()
    assert _predict(run_dir, "--images", str(images), "--out", str(tmp_path / "own"), *own) == 0
    assert "resampled" not in capsys.readouterr().err
    np.testing.assert_array_equal(motion(tmp_path / "own", "frames"), motion(tmp_path / "plain", "frames"))
    wide = ["--fx", str(other.fx), "--fy", str(other.fy), "--cx", str(other.cx), "--cy", str(other.cy)]
    assert _predict(run_dir, "--images", str(images), "--out", str(tmp_path / "wide"), *wide) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "resampled to the model's camera" in line]
    assert len(notes) == 1 and f"fx {other.fx:.2f}" in notes[0] and f"the model's fx {model.fx:.2f}" in notes[0]
    assert _predict(run_dir, "--images", str(by_hand), "--out", str(tmp_path / "hand")) == 0
    np.testing.assert_allclose(motion(tmp_path / "wide", "frames"), motion(tmp_path / "hand", "by_hand"), atol=1e-6)
    assert not np.allclose(motion(tmp_path / "wide", "frames"), motion(tmp_path / "plain", "frames"), atol=1e-6)
    for bad, fragment in ((["--data", str(foreign), "--fx", "300"], "--calib/--fx/--fy/--cx/--cy go with --images or --video"),
                          (["--images", str(images), "--fy", "300"], "--fy/--cx/--cy need --fx")):
        assert _predict(run_dir, *bad, "--out", str(tmp_path / "bad")) == 2
        assert fragment in capsys.readouterr().err


def test_the_mirror_average_gives_the_mirrored_motion_of_a_mirrored_window(run, session_trained_run):
    """With the mirror average, a window and its mirror (augmentations.mirror_flow) get mirrored motions
    (geometry.mirror_6dof) exactly; the model alone does not: the average is what makes it so."""
    from vocal_jax.data import pipeline
    from vocal_jax.data.augmentations import mirror_flow
    from vocal_jax.predict import load_run, predict_trajectory

    run_dir, _ = run
    cache = session_trained_run.cache

    def mirrored(batches):
        for batch, valid in batches:
            yield {**batch, "flow": mirror_flow(batch["flow"])}, valid

    def motions(mirror_average: bool) -> tuple[np.ndarray, np.ndarray]:
        loaded = load_run(run_dir, mirror_average=mirror_average)
        assert loaded.mirror_average is mirror_average
        batches = lambda: pipeline.eval_batches(cache, "02", batch_size=loaded.batch_size)  # noqa: E731
        return predict_trajectory(loaded, batches()).motion, predict_trajectory(loaded, mirrored(batches())).motion

    plain, plain_of_mirror = motions(False)
    averaged, averaged_of_mirror = motions(True)
    np.testing.assert_allclose(averaged_of_mirror, geometry.mirror_6dof(averaged), rtol=1e-6, atol=1e-9)
    assert not np.allclose(plain_of_mirror, geometry.mirror_6dof(plain), rtol=1e-3, atol=1e-6)
    # The average lies between the model's two readings of every pair.
    np.testing.assert_allclose(averaged, 0.5 * (plain + geometry.mirror_6dof(plain_of_mirror)), rtol=1e-6, atol=1e-9)


def test_eval_says_whether_it_averaged_with_the_mirror_or_took_the_temporal_median(run, tmp_path, capsys):
    """Both off by default, on with `--mirror-average` / `--median K`: the metrics and the report
    say which; the mirror changes the poses, the median's poses chain the median of the plain
    run's motions; an even K is refused in one line."""
    from vocal_jax.predict import temporal_median

    run_dir, foreign = run
    motion, saved = {}, {}
    for name, flags in (("plain", ()), ("mirror", ("--mirror-average",)), ("median", ("--median", "5"))):
        out = tmp_path / name
        args = ["eval", str(run_dir), "--data", str(foreign), "--sequences", "02", "--out", str(out), "--no-progress", "--no-classical", *flags]
        assert cli.main(args) == 0
        saved[name] = json.loads((out / "metrics.json").read_text())["checkpoint"]
        report = (out / "report.md").read_text()
        assert ("mirror average" in report) is (name == "mirror") and ("temporal median" in report) is (name == "median")
        motion[name] = geometry.sixdof_from_se3(geometry.relative_motions(kitti.read_poses(out / "poses" / "02.txt")))
    assert [(c["mirror_average"], c["median"]) for c in saved.values()] == [(False, 1), (True, 1), (False, 5)]
    assert not np.allclose(motion["mirror"], motion["plain"], atol=1e-6)
    np.testing.assert_allclose(motion["median"], temporal_median(motion["plain"], 5), atol=2e-5)
    assert not np.allclose(motion["median"], motion["plain"], atol=1e-6)
    assert cli.main(["eval", str(run_dir), "--median", "4"]) == 2
    assert "an odd number of pairs" in capsys.readouterr().err


def test_eval_turns_a_camera_looking_down_to_the_models_mount_and_its_motions_back(run, tmp_path, capsys):
    """`--camera-pitch DEG` (docs/conventions.md §3): the frames are turned to the model's mount
    before the flow, and the model's motions come back in the footage camera's axes: turned by
    the same rotation once more, the written motions are what the model reads from the turned
    frames' flow. One line and the report say so; a pitch beyond ±30° is refused in one line."""
    from vocal_jax.data import cache, pipeline
    from vocal_jax.predict import load_run, predict_trajectory

    run_dir, foreign = run
    out = tmp_path / "pitched"
    args = ["eval", str(run_dir), "--data", str(foreign), "--sequences", "02", "--out", str(out), "--no-progress", "--no-classical"]
    assert cli.main([*args, "--camera-pitch", "1.5"]) == 0
    assert "looking 1.50° below its travel" in capsys.readouterr().err
    assert "looks 1.50° below its direction of travel" in (out / "report.md").read_text()
    loaded = load_run(run_dir)
    rotation = cache.sequence_camera(kitti.open_sequence(foreign, "02"), pitch=np.radians(1.5)).rotation_to(loaded.meta.camera)
    read = predict_trajectory(loaded, pipeline.eval_batches(out / "flow_cache", "02", batch_size=loaded.batch_size)).motion
    written = geometry.relative_motions(kitti.read_poses(out / "poses" / "02.txt"))
    np.testing.assert_allclose(geometry.change_frame(written, rotation.T), geometry.se3_from_6dof(read), atol=2e-5)
    assert not np.allclose(written, geometry.se3_from_6dof(read), atol=1e-4)  # the axes did change
    assert cli.main(["eval", str(run_dir), "--camera-pitch", "45"]) == 2
    assert "within ±30" in capsys.readouterr().err


def test_the_temporal_median_drops_a_few_wrong_pairs_and_keeps_steady_motion():
    """docs/conventions.md §9: each number is the median of the K pairs centred on its pair,
    the window cut at the ends; a ramp (steady acceleration) passes unchanged away from them."""
    from vocal_jax.predict import temporal_median

    rng = np.random.default_rng(0)
    ramp = np.linspace(0.5, 1.5, 40)[:, None] * np.ones((1, 6))
    np.testing.assert_allclose(temporal_median(ramp, 9)[4:-4], ramp[4:-4], atol=1e-12)
    flipped = ramp.copy()
    flipped[20:23, 4] = -flipped[20:23, 4]  # three pairs of failed flow turn the other way
    got = temporal_median(flipped, 9)[:, 4]
    step = ramp[1, 4] - ramp[0, 4]
    assert (got > 0).all(), "no pair keeps the flipped sign"
    # Three wrong pairs of nine shift the median by at most three places of the true values.
    np.testing.assert_allclose(got[4:-4], ramp[4:-4, 4], atol=3 * step + 1e-12)
    x = rng.normal(size=(7, 6))
    got = temporal_median(x, 5)
    np.testing.assert_array_equal(got[3], np.median(x[1:6], axis=0))
    np.testing.assert_array_equal(got[0], np.median(x[:3], axis=0))  # the window cut at the start
    np.testing.assert_array_equal(got[6], np.median(x[4:], axis=0))
    np.testing.assert_array_equal(temporal_median(x, 1), x)
