"""Tests of vocal_jax.synth.dataset: KITTI-layout output, determinism, and the physics of the
rendered frames (dense flow against depth and pose). The geometric pose method on a rendered
drive: tests/test_baselines.py."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import one_line_error
from vocal_jax import cli, geometry
from vocal_jax.data import kitti
from vocal_jax.synth import scene, dataset
from vocal_jax.synth.dataset import RenderOptions, ensure_rendered
from vocal_jax.synth.paths import car_path
from vocal_jax.synth.render import render
from vocal_jax.flow import FarnebackParams, FlowWindow, farneback, pair_flow

SMALL = (320, 96)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_frames(tmp_path: Path) -> None:
    dataset.synthesize(tmp_path / "a", ["00", "01"], frames=3, seed=5, size=SMALL, depth=True, progress=False)
    dataset.synthesize(tmp_path / "b", ["00", "01"], frames=3, seed=5, size=SMALL, depth=True, progress=False)
    dataset.synthesize(tmp_path / "c", ["00"], frames=3, seed=6, size=SMALL, progress=False)
    a, b, c = (_files(tmp_path / x) for x in "abc")
    assert len(a) == 2 * (3 + 3 + 3) + 2  # images, depth maps, calib, times and world.json per sequence; poses
    assert a == b
    png = "sequences/00/image_0/000001.png"
    assert c[png] != a[png] and c["poses/00.txt"] != a["poses/00.txt"]
    # Sequences of one run differ from each other too (their seeds derive from the name).
    assert a[png] != a[png.replace("/00/", "/01/")]


def test_layout_reads_back_as_kitti(tmp_path: Path) -> None:
    dataset.synthesize(tmp_path, ["04"], frames=4, seed=1, size=SMALL, depth=True, progress=False)
    seq = kitti.open_sequence(tmp_path, "04")
    assert len(seq.images) == 4
    np.testing.assert_allclose(seq.intrinsics, dataset.kitti_intrinsics(SMALL), rtol=1e-9)
    np.testing.assert_allclose(seq.poses, car_path(4, seed=dataset.sequence_seed(1, "04")), atol=1e-8)
    np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2, 0.3], atol=1e-9)
    image = kitti.read_image(seq.images[2])
    assert image.shape == (SMALL[1], SMALL[0]) and image.dtype == np.uint8 and image.std() > 10
    depth = np.load(tmp_path / "sequences" / "04" / "depth" / "000002.npy")
    assert depth.shape == image.shape and depth.dtype == np.float32
    assert (depth[np.isfinite(depth)] > 0).all()


def test_full_size_intrinsics_are_kitti() -> None:
    np.testing.assert_allclose(dataset.kitti_intrinsics((1241, 376)), [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])


def test_replay_writes_one_sequence_with_the_input_poses(tmp_path: Path) -> None:
    rel = np.tile([0.01, 0.0, 0.8, 0.0, 0.02, 0.001], (5, 1))
    poses = geometry.chain(geometry.se3_from_6dof(rel))
    dataset.synthesize(tmp_path, ["07", "08"], frames=None, seed=0, poses=poses, size=SMALL, progress=False)
    assert sorted(p.name for p in (tmp_path / "sequences").iterdir()) == ["07"]
    np.testing.assert_allclose(kitti.read_poses(tmp_path / "poses" / "07.txt"), poses, rtol=1e-8, atol=1e-9)
    # A shorter rerun keeps only the first frames and removes the stale ones.
    dataset.synthesize(tmp_path, ["07"], frames=3, seed=0, poses=poses, size=SMALL, progress=False, overwrite=True)
    assert len(kitti.open_sequence(tmp_path, "07").images) == 3


def test_bad_input_messages(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sequence names"):
        dataset.synthesize(tmp_path, ["../x"], frames=2, seed=0, size=SMALL, progress=False)
    with pytest.raises(ValueError, match="frames"):
        dataset.synthesize(tmp_path, ["00"], frames=0, seed=0, size=SMALL, progress=False)
    with pytest.raises(ValueError, match=r"\(n, 4, 4\)"):
        dataset.synthesize(tmp_path, ["00"], frames=None, seed=0, poses=np.eye(4), size=SMALL, progress=False)
    with pytest.raises(ValueError, match="image size"):
        dataset.kitti_intrinsics((0, 10))


# --------------------------------------------------------------------------- physics


def _flow_errors(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Farneback against the true flow on frames 20 → 21 of a 0.6 m/frame, 0.01 rad/frame turn.

    Returns:
      end-point errors and true flow magnitudes (px) on the valid pixels, whether each of
      them is sky, and the valid fraction of the image.
    """
    rel = np.tile([0.0, 0.0, 0.6, 0.001, 0.01, -0.001], (40, 1))
    poses = geometry.chain(geometry.se3_from_6dof(rel))
    world = scene.build_world(poses, seed=seed, family=scene.FAMILIES["textured"])  # well posed on every pixel
    k, size = dataset.kitti_intrinsics(), dataset.KITTI_SIZE
    (img0, d0), (img1, d1) = render(world, poses[20], k, size), render(world, poses[21], k, size)
    flow = farneback(img0, img1)
    truth, z_next = geometry.rigid_flow(d0, geometry.relative_motions(poses[20:22])[0], k)

    h, w = d0.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    tu, tv = (u + truth[..., 0]).astype(np.float32), (v + truth[..., 1]).astype(np.float32)
    magnitude = np.linalg.norm(truth, axis=-1)
    valid = (tu > FLOW_MARGIN) & (tu < w - 1 - FLOW_MARGIN) & (tv > FLOW_MARGIN) & (tv < h - 1 - FLOW_MARGIN)
    valid &= magnitude < FLOW_RANGE
    # Smooth depth (no occlusion edge within 3 px) and the same surface seen in the next frame.
    inv0 = np.where(np.isfinite(d0), 1.0 / d0, 0.0).astype(np.float32)
    box = np.ones((7, 7), np.uint8)
    valid &= cv2.dilate(inv0, box) - cv2.erode(inv0, box) <= 0.05 * cv2.dilate(inv0, box) + 1e-9
    inv1_at = cv2.remap(np.where(np.isfinite(d1), 1.0 / d1, 0.0).astype(np.float32), tu, tv, cv2.INTER_NEAREST)
    inv_pred = np.where(np.isfinite(z_next), 1.0 / np.maximum(z_next, 1e-6), 0.0)
    valid &= np.abs(inv1_at - inv_pred) <= 0.03 * inv_pred + 1e-9
    epe = np.linalg.norm(flow - truth, axis=-1)[valid]
    return epe, magnitude[valid], np.isinf(d0[valid]), float(valid.mean())


FLOW_MARGIN = 10
"""Pixels whose true flow ends within this many pixels of the border are not compared."""
FLOW_RANGE = 25.0
"""Pixels whose true flow exceeds this (px) are not compared: beyond Farneback's reach with
the paper's 3 levels and 15 px windows (docs/conventions.md §3), so they test the estimator, not the renderer."""


@pytest.mark.parametrize("seed", [13, 14])
def test_farneback_flow_agrees_with_depth_and_pose(seed: int) -> None:
    """The physics: Farneback flow (the settings of docs/conventions.md §3) on two rendered 1241×376 frames against the
    flow that the rendered depth and the true relative pose induce (0.6 m forward, 0.01 rad/frame
    turn). Compared: pixels whose true flow stays 10 px inside the image and under 25 px, whose
    depth is smooth over 7×7 and which are not occluded in the next frame (44 / 55 % of the
    image). Reached, seeds 13 / 14: median end-point error 0.10 / 0.043 px (median true flow
    8.7 / 8.4 px), 0.14 / 0.12 px off the sky (73 / 42 % of the compared pixels); median
    relative error 1.1 % / 0.5 %."""
    epe, magnitude, sky, valid = _flow_errors(seed)
    assert valid > 0.4
    assert np.median(magnitude) > 3.0 and (~sky).mean() > 0.3  # real motion, real geometry
    assert np.median(epe) < 0.25
    assert np.median(epe[~sky]) < 0.4
    assert np.median(epe / np.maximum(magnitude, 0.1)) < 0.05


def test_synth_refuses_to_replace_a_sequence_but_the_cache_redraws_an_incomplete_or_changed_one(tmp_path, capsys):
    """Fault: `synth --out ROOT` silently replaced an existing sequence (30 frames became 10). Now
    it is refused unless --overwrite; the project's own cache (ensure_rendered) still re-renders an
    incomplete synthetic sequence, or one of another world family than asked."""
    root = tmp_path / "root"
    synth = ["synth", "--out", str(root), "--size", "96x32", "--no-progress"]
    assert cli.main([*synth, "--frames", "3"]) == 0
    capsys.readouterr()
    assert cli.main([*synth, "--frames", "2"]) == 2
    one_line_error(capsys, "sequence 00 exists already", "--overwrite")
    assert len(kitti.open_sequence(root, "00")) == 3
    assert cli.main([*synth, "--frames", "2", "--overwrite"]) == 0
    assert len(kitti.open_sequence(root, "00")) == 2
    options = RenderOptions(frames=3, size=(96, 32), seed=0)
    ensure_rendered(root, ["00"], options, progress=False)
    assert len(kitti.open_sequence(root, "00")) == 3
    # A render killed before its last frame leaves its record marked incomplete: drawn again.
    record = root / "sequences" / "00" / "world.json"
    made = json.loads(record.read_text())
    assert made["complete"] is True
    record.write_text(json.dumps({**made, "complete": False}))
    ensure_rendered(root, ["00"], options, progress=False)
    assert json.loads(record.read_text())["complete"] is True
    # A sequence of another world family than the config asks is drawn again, in that family.
    parking = RenderOptions(frames=3, size=(96, 32), seed=0, worlds={"00": "parking"})
    ensure_rendered(root, ["00"], parking, progress=False)
    assert json.loads(record.read_text())["family"] == "parking"


@pytest.mark.parametrize(
    ("size", "crop", "margin", "below"),
    [((1241, 376), 224, 32, 0), ((400, 160), 96, 32, 0), ((400, 160), 96, 5, 0), ((401, 161), 97, 13, 0), ((400, 160), 150, 32, 0), ((120, 100), 96, 32, 0),
     ((400, 160), 96, 400, 0), ((1241, 376), 224, 32, 64), ((400, 160), 96, 5, 20)],
)
def test_the_training_window_holds_the_flow_region_and_shares_the_frames_centre_crop(size, crop, margin, below) -> None:
    flow_window = FlowWindow("crop", crop, crop, margin, below)
    width, height = size
    region = flow_window.region(height, width)
    window = dataset.centred_window(size, crop, region, 1 << FarnebackParams().levels)
    if window is None:  # no window smaller than the frame works: the full frame
        assert margin >= max(size) or crop + 2 * margin >= min(size)
        return
    left, top, w, h = window
    assert 0 <= left and 0 <= top and left + w <= width and top + h <= height
    # Its centre crop is the frame's, and the flow runs on the same pixels of it.
    assert (left + (w - crop) // 2, top + (h - crop) // 2) == ((width - crop) // 2, (height - crop) // 2)
    r = flow_window.region(h, w)
    assert (r[0] + top, r[1] + top, r[2] + left, r[3] + left) == region


@pytest.mark.parametrize("below", [0, 20])
def test_a_windowed_sequence_is_the_full_sequences_window_with_its_calibration_and_flow(tmp_path: Path, below: int) -> None:
    size, crop = (400, 160), 96
    flow_window = FlowWindow("crop", crop, crop, 32, below)
    window = dataset.centred_window(size, crop, flow_window.region(size[1], size[0]), 8)
    left, top, w, h = window
    common = dict(frames=3, seed=1, size=size, depth=True, progress=False, worlds="downtown")
    dataset.synthesize(tmp_path / "full", ["00"], **common)
    dataset.synthesize(tmp_path / "win", ["00"], windows={"00": window}, **common)
    full, win = kitti.open_sequence(tmp_path / "full", "00"), kitti.open_sequence(tmp_path / "win", "00")
    np.testing.assert_allclose(win.intrinsics[:2, 2], full.intrinsics[:2, 2] - [left, top], atol=1e-6)
    assert dataset.read_world(tmp_path / "win", "00")["window"] == list(window)
    assert "window" not in dataset.read_world(tmp_path / "full", "00")
    a = [kitti.read_image(p) for p in full.images]
    b = [kitti.read_image(p) for p in win.images]
    for i, (x, y) in enumerate(zip(a, b)):
        assert y.shape == (h, w)
        np.testing.assert_array_equal(y, x[top : top + h, left : left + w])
        depth = np.load(tmp_path / "full" / "sequences" / "00" / "depth" / f"{i:06d}.npy")
        np.testing.assert_array_equal(np.load(tmp_path / "win" / "sequences" / "00" / "depth" / f"{i:06d}.npy"), depth[top : top + h, left : left + w])
    # The flow window the cache stores (pair_flow on the region) is the same from both, with the
    # frames' contrast equalised first too (its tiles are the region's), and with Farneback at half
    # resolution (its blocks are the region's).
    half = dataclasses.replace(flow_window, mode="crop_resize", size=32, equalize=4.0, scale=2)
    for fw in (flow_window, dataclasses.replace(flow_window, equalize=4.0), half):
        for i in range(len(a) - 1):
            np.testing.assert_array_equal(pair_flow(b[i], b[i + 1], fw), pair_flow(a[i], a[i + 1], fw))


def test_a_sequence_rendered_with_another_window_is_drawn_again(tmp_path: Path) -> None:
    size = (200, 80)
    options = RenderOptions(frames=2, size=size, seed=0, windows={"00": (40, 8, 120, 64)})
    ensure_rendered(tmp_path, ["00@2"], options, progress=False)
    assert kitti.read_image(kitti.open_sequence(tmp_path, "00").images[0]).shape == (64, 120)
    assert dataset.is_rendered(tmp_path, "00", options)
    other = RenderOptions(frames=2, size=size, seed=0, windows={"00": (48, 8, 104, 64)})
    full = RenderOptions(frames=2, size=size, seed=0)
    assert not dataset.is_rendered(tmp_path, "00", other) and not dataset.is_rendered(tmp_path, "00", full)
    assert ensure_rendered(tmp_path, ["00"], other, progress=False) == ["00"]
    assert kitti.read_image(kitti.open_sequence(tmp_path, "00").images[0]).shape == (64, 104)
    assert ensure_rendered(tmp_path, ["00"], full, progress=False) == ["00"]
    assert kitti.read_image(kitti.open_sequence(tmp_path, "00").images[0]).shape == (80, 200)


def test_render_options_window_the_training_and_validation_drives_only() -> None:
    from vocal_jax import config as config_lib
    from vocal_jax.loop import render_options

    c = config_lib.base_config()
    c.data.synthetic.enabled = True
    c.data.train_sequences, c.data.val_sequences, c.data.test_sequences = ["00", "01@2", "03"], ["02"], ["03", "04"]
    options = render_options(c)
    assert set(options.windows) == {"00", "01", "02"}  # 03 is also a test drive: full frames
    assert options.windows["00"] == (472, 40, 296, 296)  # 5.3× fewer pixels than 1241×376
    assert options.record("01")["window"] == [472, 40, 296, 296] and "window" not in options.record("04")
    c.data.crop_below = 64  # the window reaches row 364 of 376: the rendered window, every row
    assert render_options(c).windows["00"] == (472, 0, 296, 376)
    c.data.crop_below = 0
    c.data.flow_mode, c.model.input_size = "resize", 64
    assert render_options(c).windows == {}
