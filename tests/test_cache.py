"""The flow cache: contents, reuse, invalidation, crash-safe resume, parallel workers, errors."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import one_line_error
from vocal_jax import cli, geometry
from vocal_jax.data import cache, kitti
from vocal_jax.flow import FLOW_MARGIN, FlowWindow, pair_flow

SMALL = FlowWindow("crop_resize", crop=96, size=32)


def test_prepare_and_load(toy_root, tmp_path):
    out = tmp_path / "cache"
    assert cache.prepare(toy_root, out, ["00", "01"], window=SMALL, chunk=3, progress=False) == {"00": "computed", "01": "computed"}
    flows, labels = cache.load_sequence(out, "00")
    seq = kitti.open_sequence(toy_root, "00")
    assert flows.shape == (8, 32, 32, 2) and flows.dtype == np.float16 and isinstance(flows, np.memmap)
    np.testing.assert_allclose(labels, geometry.relative_6dof(seq.poses))
    direct = pair_flow(kitti.read_image(seq.images[4]), kitti.read_image(seq.images[5]), SMALL)
    np.testing.assert_allclose(flows[4].astype(np.float32), direct, atol=2e-3 * (1 + np.abs(direct).max()))
    assert not list((out / "00").glob(".work-*")), "work folder left behind"
    manifest = json.loads((out / "00" / "manifest.json").read_text())
    assert manifest["farneback"]["winsize"] == 15 and manifest["window"]["size"] == 32


def test_reuse_and_invalidation(toy_root, tmp_path):
    out = tmp_path / "cache"
    cache.prepare(toy_root, out, ["00"], window=SMALL, progress=False)
    stamp = (out / "00" / "flows.npy").stat().st_mtime_ns
    assert cache.prepare(toy_root, out, ["00"], window=SMALL, progress=False) == {"00": "cached"}
    assert (out / "00" / "flows.npy").stat().st_mtime_ns == stamp
    # A changed parameter recomputes.
    assert cache.prepare(toy_root, out, ["00"], window=FlowWindow("crop_resize", crop=96, size=24), progress=False) == {"00": "computed"}
    assert cache.load_sequence(out, "00")[0].shape[1] == 24
    # So does a window reaching below the centre square: (rows, columns) of its own aspect.
    tall = FlowWindow("crop_resize", crop=96, size=24, below=8)
    assert cache.prepare(toy_root, out, ["00"], window=tall, progress=False) == {"00": "computed"}
    flows = cache.load_sequence(out, "00")[0]
    assert flows.shape[1:] == (26, 24, 2)
    seq = kitti.open_sequence(toy_root, "00")
    direct = pair_flow(kitti.read_image(seq.images[0]), kitti.read_image(seq.images[1]), tall)
    np.testing.assert_allclose(flows[0].astype(np.float32), direct, atol=2e-3 * (1 + np.abs(direct).max()))
    # A changed source file recomputes.
    img = toy_root / "sequences" / "00" / "image_0" / "000003.png"
    kitti.write_image(img, 255 - kitti.read_image(img))
    assert cache.prepare(toy_root, out, ["00"], window=FlowWindow("crop_resize", crop=96, size=24), progress=False) == {"00": "computed"}
    # A changed pose file too.
    poses_path = toy_root / "poses" / "00.txt"
    poses = kitti.read_poses(poses_path)
    poses[3:, 0, 3] += 1.0
    kitti.write_poses(poses_path, poses)
    assert cache.prepare(toy_root, out, ["00"], window=FlowWindow("crop_resize", crop=96, size=24), progress=False) == {"00": "computed"}
    np.testing.assert_allclose(cache.load_sequence(out, "00")[1], geometry.relative_6dof(kitti.read_poses(poses_path)))


def test_another_margin_or_an_older_cache_is_recomputed(toy_root, tmp_path, capsys):
    """The margin is part of the window in the manifest (docs/conventions.md §3): a cache made with
    another margin, or by a version that computed the flow on the whole frame, is computed again."""
    out = tmp_path / "cache"
    wide = FlowWindow("crop_resize", crop=96, size=32, margin=4)
    cache.prepare(toy_root, out, ["00"], window=wide, progress=False)
    assert json.loads((out / "00" / "manifest.json").read_text())["window"]["margin"] == 4
    assert cache.prepare(toy_root, out, ["00"], window=SMALL, progress=False) == {"00": "computed"}
    assert "flow on the crop + 4 px); computing" in capsys.readouterr().err
    assert json.loads((out / "00" / "manifest.json").read_text())["window"] == {"mode": "crop_resize", "crop": 96, "size": 32, "margin": FLOW_MARGIN, "below": 0, "equalize": 0.0, "scale": 1}
    assert cache.prepare(toy_root, out, ["00"], window=SMALL, progress=False) == {"00": "cached"}
    # A version-2 manifest (full-frame flow, no margin) is not read as this one.
    path = out / "00" / "manifest.json"
    old = json.loads(path.read_text())
    old["version"] = 2
    del old["window"]["margin"]
    path.write_text(json.dumps(old, sort_keys=True))
    with pytest.raises(cache.CacheError, match="flow cache of format 2"):
        cache.load_sequence(out, "00")
    assert cache.prepare(toy_root, out, ["00"], window=SMALL, progress=False) == {"00": "computed"}
    assert "centre 96×96 crop resized to 32×32, flow on the whole frame); computing" in capsys.readouterr().err
    assert cache.read_manifest(out, "00")["version"] == cache.CACHE_VERSION


_KILL_SCRIPT = """
import sys, time
from vocal_jax.data import cache
from vocal_jax.flow import FlowWindow
real = cache._compute_chunk
def slow(*a):
    n = real(*a)
    time.sleep(0.3)
    return n
cache._compute_chunk = slow
cache.prepare(sys.argv[1], sys.argv[2], ["00", "01"], window=FlowWindow("crop_resize", crop=96, size=32), chunk=2, progress=False)
"""


def test_resume_after_kill_9(toy_root, tmp_path, monkeypatch):
    out = tmp_path / "cache"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(toy_root), str(out)], env=env)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("00/.work-*/chunk_*.npy"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = sorted(p.name for p in out.glob("00/.work-*/chunk_*.npy"))
    assert len(finished) >= 2, "the run was killed before finishing any chunk"
    assert not (out / "00" / "manifest.json").exists()
    with pytest.raises(cache.CacheError, match="no complete flow cache for sequence 00"):
        cache.load_sequence(out, "00")

    computed = []
    real = cache._compute_chunk

    def recording(images, window, params, out_path, resample=None):
        computed.append(Path(out_path).name)
        return real(images, window, params, out_path, resample)

    monkeypatch.setattr(cache, "_compute_chunk", recording)
    cache.prepare(toy_root, out, ["00", "01"], window=SMALL, chunk=2, progress=False)
    assert not set(finished) & set(computed[: len(finished)]), "finished chunks were recomputed"
    assert len(computed) == (4 - len(finished)) + 6  # 8 pairs of 00 in 4 chunks; 12 pairs of 01 in 6
    fresh = tmp_path / "fresh"
    monkeypatch.setattr(cache, "_compute_chunk", real)
    cache.prepare(toy_root, fresh, ["00", "01"], window=SMALL, chunk=2, progress=False)
    for name in ("00", "01"):
        np.testing.assert_array_equal(cache.load_sequence(out, name)[0], cache.load_sequence(fresh, name)[0])


def test_two_workers_equal_one(toy_root, tmp_path):
    cache.prepare(toy_root, tmp_path / "a", ["00", "01"], window=SMALL, chunk=3, workers=1, progress=False)
    cache.prepare(toy_root, tmp_path / "b", ["00", "01"], window=SMALL, chunk=3, workers=2, progress=False)
    for name in ("00", "01"):
        np.testing.assert_array_equal(cache.load_sequence(tmp_path / "a", name)[0], cache.load_sequence(tmp_path / "b", name)[0])


@pytest.mark.parametrize("workers", [1, 2])
def test_corrupt_frame_is_named(toy_root, tmp_path, workers):
    bad = toy_root / "sequences" / "01" / "image_0" / "000007.png"
    bad.write_bytes(bad.read_bytes()[:100])
    with pytest.raises(kitti.KittiFormatError, match=r"01/image_0/000007\.png: truncated PNG"):
        cache.prepare(toy_root, tmp_path / "c", ["00", "01"], window=SMALL, workers=workers, progress=False)


def test_a_frame_of_another_size_is_named_with_both_sizes(toy_root, tmp_path):
    import cv2

    bad = toy_root / "sequences" / "01" / "image_0" / "000005.png"
    frame = cv2.imread(str(bad), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(bad), cv2.resize(frame, (frame.shape[1] + 8, frame.shape[0])))
    h, w = frame.shape
    with pytest.raises(kitti.KittiFormatError, match=rf"01/image_0/000005\.png: frame size {w + 8}×{h} differs from \S+01/image_0/00000\d\.png's {w}×{h}"):
        cache.prepare(toy_root, tmp_path / "c", ["00", "01"], window=SMALL, workers=1, progress=False)


def test_validation_happens_before_work(toy_root, tmp_path):
    (toy_root / "poses" / "01.txt").write_text("1 0 0\n")
    with pytest.raises(kitti.KittiFormatError, match=r"01\.txt:1: expected 12 numbers"):
        cache.prepare(toy_root, tmp_path / "c", ["00", "01"], window=SMALL, progress=False)
    assert not (tmp_path / "c").exists()


def test_a_cache_of_another_window_is_named_before_it_is_recomputed(toy_root, tmp_path, capsys):
    out = tmp_path / "cache"
    cache.prepare(toy_root, out, ["00"], window=FlowWindow("crop", crop=96, size=96), progress=False)
    assert "note" not in capsys.readouterr().err
    status = cache.prepare(toy_root, out, ["00"], window=FlowWindow("crop_resize", crop=96, size=32), progress=False)
    err = capsys.readouterr().err
    assert status == {"00": "computed"}
    m = FLOW_MARGIN
    assert f"holds the flow of another window (centre 96×96 crop, flow on the crop + {m} px); computing the centre 96×96 crop resized to 32×32, flow on the crop + {m} px" in err
    assert cache.load_sequence(out, "00")[0].shape[1:] == (32, 32, 2)
    # A manifest of an older vocal-jax, whose window lacks a setting added since, is not
    # called another window: the note says what it is.
    manifest_path = out / "00" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    del manifest["window"]["below"]
    manifest_path.write_text(json.dumps(manifest))
    assert cache.prepare(toy_root, out, ["00"], window=FlowWindow("crop_resize", crop=96, size=32), progress=False) == {"00": "computed"}
    err = capsys.readouterr().err
    assert "holds the flow of this window, recorded by an older vocal-jax" in err and "another window" not in err
    # Frames equalised before the flow are another window's flow too.
    plain = cache.load_sequence(out, "00")[0].copy()
    equalised = FlowWindow("crop_resize", crop=96, size=32, equalize=4.0)
    assert cache.prepare(toy_root, out, ["00"], window=equalised, progress=False) == {"00": "computed"}
    assert f"computing the centre 96×96 crop resized to 32×32, flow on the crop + {m} px, contrast equalised (CLAHE clip 4)" in capsys.readouterr().err
    assert not np.array_equal(cache.load_sequence(out, "00")[0], plain)
    # So is Farneback at another resolution.
    half = FlowWindow("crop_resize", crop=96, size=32, equalize=4.0, scale=2)
    assert cache.prepare(toy_root, out, ["00"], window=half, progress=False) == {"00": "computed"}
    assert "contrast equalised (CLAHE clip 4), Farneback at 1/2 resolution this run needs" in capsys.readouterr().err


def test_a_frame_skip_is_the_same_drive_k_times_as_fast(toy_root, tmp_path):
    """``NN@2`` (docs/conventions.md §11): every second frame; each pair's label is the motion
    over two frames, the composition of the two one-frame motions, and its flow is the flow
    between frames 2i and 2i + 2."""
    out = tmp_path / "cache"
    assert cache.prepare(toy_root, out, ["00", "00@2"], window=SMALL, chunk=3, progress=False) == {"00": "computed", "00@2": "computed"}
    seq = kitti.open_sequence(toy_root, "00")
    flows, labels = cache.load_sequence(out, "00@2")
    assert flows.shape == (4, 32, 32, 2)  # frames 0, 2, 4, 6, 8
    one = cache.load_sequence(out, "00")[1]
    for i in range(4):
        composed = geometry.se3_from_6dof(one[2 * i]) @ geometry.se3_from_6dof(one[2 * i + 1])
        np.testing.assert_allclose(geometry.se3_from_6dof(labels[i]), composed, atol=1e-9)
    direct = pair_flow(kitti.read_image(seq.images[2]), kitti.read_image(seq.images[4]), SMALL)
    np.testing.assert_allclose(flows[1].astype(np.float32), direct, atol=2e-3 * (1 + np.abs(direct).max()))
    # The files it reads are 00's: a changed pose file of 00 makes 00@2 stale too.
    manifest = json.loads((out / "00@2" / "manifest.json").read_text())
    assert len(manifest["sources"]["images"]) == 5
    with pytest.raises(kitti.KittiFormatError, match="a frame skip is NAME@K"):
        kitti.open_sequence(toy_root, "00@x")
    with pytest.raises(kitti.KittiFormatError, match="hold no pair 20 frames apart"):
        kitti.open_sequence(toy_root, "00@20")


def test_a_truncated_flow_file_is_named_and_computed_again(toy_root, tmp_path):
    """Fault: a truncated flows.npy was reported `cached` and training died in numpy (mmap length
    is greater than file size). Now the manifest records the arrays' sizes: loading says
    CacheError naming the file, and prepare computes the damaged sequence again."""
    out = tmp_path / "cache"
    cache.prepare(toy_root, out, ["00", "01"], window=SMALL, progress=False)
    good = np.array(cache.load_sequence(out, "00")[0])
    flows = out / "00" / "flows.npy"
    flows.write_bytes(flows.read_bytes()[:-1000])
    with pytest.raises(cache.CacheError, match=r"00/flows\.npy has \d+ bytes, the manifest records \d+"):
        cache.load_sequence(out, "00")
    assert cache.prepare(toy_root, out, ["00", "01"], window=SMALL, progress=False) == {"00": "computed", "01": "cached"}
    np.testing.assert_array_equal(cache.load_sequence(out, "00")[0], good)


def test_a_window_larger_than_the_frames_is_refused_before_any_flow(toy_root, tmp_path, capsys):
    """Fault: the default 224 crop on 240×120 frames failed at flow time with a traceback. Now
    prepare checks the window against the first frame before any flow, naming both sizes."""
    assert cli.main(["prepare", "--data", str(toy_root), "--cache", str(tmp_path / "c"), "--workers", "1"]) == 2
    one_line_error(capsys, "000000.png: frames are 240×120", "224×224 flow window")
    assert not (tmp_path / "c").exists()


def _render_drive(root: Path, name: str, k: np.ndarray, size: tuple[int, int], poses: np.ndarray, world) -> None:
    """One rendered drive (``poses`` through ``world``) seen by camera ``k``, in the KITTI layout."""
    from vocal_jax.synth import dataset, worlds
    from vocal_jax.synth.camera import CameraEffects

    frames = dataset.Frames(world, poses, k, size, family=worlds.family("textured"), effects=CameraEffects(), seed=3)
    seq = root / "sequences" / name
    kitti.write_calib(seq / "calib.txt", k)
    kitti.write_poses(root / "poses" / f"{name}.txt", poses)
    for i in range(len(poses)):
        kitti.write_image(seq / "image_0" / f"{i:06d}.png", frames(i)[0])


def test_another_focal_length_is_resampled_to_the_models_camera(tmp_path, capsys):
    """One drive (1.5 m and 1.7° of turn a frame) rendered by the model's camera (fx 300), by a
    wider (fx 255) and by a narrower one (fx 345), their principal points 6 px off: without
    resampling their windows see other rays and the flow is off by 1–2 px (of ~9); resampled to
    the model's camera (docs/conventions.md §3) it is the model camera's own flow within a
    quarter pixel, its magnitude within 1 % (seen: 2.31 / 1.39 px → 0.29 / 0.25 px, ratios 1.002 /
    0.997). The manifest records both cameras and one line each says so; the model camera's own
    frames, and a crop of them like the rendered training windows, are used as they are."""
    from vocal_jax.flow import Camera
    from vocal_jax.synth import dataset, scene

    size = (320, 160)
    drive = geometry.chain(geometry.se3_from_6dof(np.tile([0.0, 0.0, 1.5, 0.0, 0.03, 0.0], (19, 1))))
    world, poses = scene.build_world(drive, seed=2, family=scene.FAMILIES["textured"]), drive[10:14]
    model_k = np.array([[300.0, 0, 159.5], [0, 300.0, 79.5], [0, 0, 1]])
    root = tmp_path / "data"
    _render_drive(root, "00", model_k, size, poses, world)
    for name, fx in (("01", 255.0), ("02", 345.0)):
        _render_drive(root, name, np.array([[fx, 0, 165.5], [0, fx, 77.5], [0, 0, 1]]), size, poses, world)
    crop = dataset.window_intrinsics(model_k, (48, 0, 224, 160))
    _render_drive(root, "03", crop, (224, 160), poses, world)  # a window of the model's camera, rendered alone
    window = FlowWindow("crop", crop=128, size=128)
    names = ["00", "01", "02", "03"]
    cache.prepare(root, tmp_path / "as_is", names, window=window, progress=False)
    capsys.readouterr()
    cache.prepare(root, tmp_path / "resampled", names, window=window, progress=False, camera=Camera.from_matrix(model_k, size))
    notes = capsys.readouterr().err.strip().splitlines()
    assert [n.split(":")[2].strip() for n in notes] == ["01", "02"], notes
    assert notes[0].startswith("vocal-jax: note: 01: fx 255.00") and "resampled to the model's camera" in notes[0]
    flows = lambda folder, name: cache.load_sequence(tmp_path / folder, name)[0].astype(np.float32)  # noqa: E731
    own = flows("as_is", "00")
    moving = np.linalg.norm(own, axis=-1) > 1.0
    assert moving.mean() > 0.5
    error = lambda f: float(np.median(np.linalg.norm(f - own, axis=-1)[moving]))  # noqa: E731
    ratio = lambda f: float(np.median(np.linalg.norm(f, axis=-1)[moving] / np.linalg.norm(own, axis=-1)[moving]))  # noqa: E731
    for name in ("01", "02"):
        before, after = flows("as_is", name), flows("resampled", name)
        assert error(before) > 1.0, (name, error(before))
        assert error(after) < 0.35 and error(after) < 0.25 * error(before) and abs(ratio(after) - 1) < 0.01, (name, error(after), ratio(after))
    np.testing.assert_array_equal(flows("resampled", "00"), own)
    np.testing.assert_allclose(flows("resampled", "03"), own, atol=0.05)
    manifests = {n: json.loads((tmp_path / "resampled" / n / "manifest.json").read_text())["camera"] for n in names}
    assert manifests["00"] is None and manifests["03"] is None
    assert manifests["01"]["from"]["fx"] == 255.0 and manifests["01"]["to"] == {"fx": 300.0, "fy": 300.0, "cx": 159.5, "cy": 79.5, "width": 320, "height": 160, "pitch": 0.0}


def test_a_camera_looking_down_is_turned_to_the_models_mount(tmp_path, capsys):
    """The drive of the test above seen by the model's camera and by the same camera mounted 2°
    down (its optical axis turned about x; the car and its path the same): as it is, the tilted
    camera's window sees the road nearer in every row and its flow is off by pixels; turned to the
    model's mount (``pitch=``, docs/conventions.md §3) it is the model camera's own flow within a
    fraction of a pixel (seen: median 1.62 px off as it is, 0.16 px turned). The manifest records the pitch and one line says so; the tilted camera's
    motions are the level camera's in its axes (geometry.change_frame)."""
    from vocal_jax.flow import Camera
    from vocal_jax.synth import scene

    size = (320, 160)
    drive = geometry.chain(geometry.se3_from_6dof(np.tile([0.0, 0.0, 1.5, 0.0, 0.03, 0.0], (19, 1))))
    world, poses = scene.build_world(drive, seed=2, family=scene.FAMILIES["textured"]), drive[10:14]
    model_k = np.array([[300.0, 0, 159.5], [0, 300.0, 79.5], [0, 0, 1]])
    tilt = np.radians(2.0)
    down = np.eye(4)
    down[:3, :3] = geometry.rotation_from_euler(np.array([-tilt, 0.0, 0.0]))  # the optical axis 2° below the level one
    root = tmp_path / "data"
    _render_drive(root, "00", model_k, size, poses, world)
    _render_drive(root, "01", model_k, size, poses @ down, world)
    model = Camera.from_matrix(model_k, size)
    window = FlowWindow("crop", crop=128, size=128)
    cache.prepare(root, tmp_path / "as_is", ["00", "01"], window=window, progress=False, camera=model)
    assert capsys.readouterr().err == ""  # the same intrinsics: nothing to resample without the pitch
    cache.prepare(root, tmp_path / "turned", ["01"], window=window, progress=False, camera=model, pitch=tilt)
    note = capsys.readouterr().err.strip()
    assert note.startswith("vocal-jax: note: 01: fx 300.00") and "looking 2.00° below its travel" in note and "resampled to the model's camera" in note
    flows = lambda folder, name: cache.load_sequence(tmp_path / folder, name)[0].astype(np.float32)  # noqa: E731
    own = flows("as_is", "00")
    moving = np.linalg.norm(own, axis=-1) > 1.0
    error = lambda f: float(np.median(np.linalg.norm(f - own, axis=-1)[moving]))  # noqa: E731
    before, after = error(flows("as_is", "01")), error(flows("turned", "01"))
    assert before > 0.5 and after < 0.3 and after < 0.3 * before, (before, after)
    manifest = json.loads((tmp_path / "turned" / "01" / "manifest.json").read_text())["camera"]
    assert manifest["from"]["pitch"] == pytest.approx(tilt) and manifest["to"]["pitch"] == 0.0
    tilted = kitti.open_sequence(root, "01")
    rotation = cache.sequence_camera(tilted, pitch=tilt).rotation_to(model)
    level = geometry.relative_motions(kitti.open_sequence(root, "00").poses)
    np.testing.assert_allclose(geometry.change_frame(level, rotation), geometry.relative_motions(tilted.poses), atol=1e-6)
