"""KITTI layout I/O: round trips, the 13-column form, and every bad-input message."""

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import one_line_error
from vocal_jax import cli, geometry
from vocal_jax.data import kitti

K = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1.0]])


def _poses(n=5, seed=0):
    rng = np.random.default_rng(seed)
    rel = np.zeros((n - 1, 6))
    rel[:, 2] = rng.uniform(0.5, 1.5, n - 1)
    rel[:, 4] = rng.normal(scale=0.05, size=n - 1)
    return geometry.chain(geometry.se3_from_6dof(rel))


def _make_sequence(root: Path, name="00", n=5, size=(40, 30)):
    seq = root / "sequences" / name
    for i in range(n):
        kitti.write_image(seq / "image_0" / f"{i:06d}.png", np.full(size[::-1], 10 * i, np.uint8))
    kitti.write_calib(seq / "calib.txt", K)
    kitti.write_times(seq / "times.txt", n)
    kitti.write_poses(root / "poses" / f"{name}.txt", _poses(n))
    return seq


def test_pose_round_trip(tmp_path):
    poses = _poses(20)
    kitti.write_poses(tmp_path / "p.txt", poses)
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert len(lines) == 20 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(kitti.read_poses(tmp_path / "p.txt"), poses, atol=1e-9)


def test_thirteen_column_form(tmp_path):
    poses = _poses(6)
    text = "".join(f"{i} " + " ".join(f"{v:.9e}" for v in p[:3].reshape(-1)) + "\n" for i, p in enumerate(poses))
    (tmp_path / "p.txt").write_text(text)
    np.testing.assert_allclose(kitti.read_poses(tmp_path / "p.txt"), poses, atol=1e-9)


def test_calib_and_times_round_trip(tmp_path):
    kitti.write_calib(tmp_path / "calib.txt", K)
    calib = kitti.read_calib(tmp_path / "calib.txt")
    np.testing.assert_allclose(calib["P0"][:, :3], K)
    assert calib["P1"][0, 3] == pytest.approx(-718.856 * 0.54)
    kitti.write_times(tmp_path / "times.txt", 4)
    np.testing.assert_allclose(kitti.read_times(tmp_path / "times.txt"), [0, 0.1, 0.2, 0.3])


def test_open_sequence(tmp_path):
    _make_sequence(tmp_path, n=5)
    seq = kitti.open_sequence(tmp_path, "00")
    assert len(seq) == 5 and seq.poses.shape == (5, 4, 4)
    np.testing.assert_allclose(seq.intrinsics, K)
    assert kitti.read_image(seq.images[3])[0, 0] == 30
    assert kitti.list_sequences(tmp_path) == ["00"]


def _line(poses, i):
    return " ".join(f"{v:.9e}" for v in poses[i][:3].reshape(-1))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda ls: ls[:2] + ["1 2 3"] + ls[3:], r"p\.txt:3: expected 12 numbers"),
        (lambda ls: ls[:1] + [ls[1].replace(ls[1].split()[3], "nan", 1)] + ls[2:], r"p\.txt:2: non-finite"),
        (lambda ls: ls[:3] + ["1 0 0 0 0 2 0 0 0 0 1 0"] + ls[4:], r"p\.txt:4: rotation is not orthonormal"),
        (lambda ls: ls[:1] + ["-1 0 0 0 0 1 0 0 0 0 1 0"] + ls[2:], r"p\.txt:2: rotation is not orthonormal .*det = -1"),
        (lambda ls: ls[:2] + ["a b c d e f g h i j k l"] + ls[3:], r"p\.txt:3: expected numbers"),
        (lambda ls: ["3 " + ls[0], "2 " + ls[1]], r"p\.txt:2: the leading index 2 does not increase"),
        (lambda ls: [], r"p\.txt: no pose lines"),
    ],
)
def test_bad_pose_files(tmp_path, mutate, message):
    poses = _poses(5)
    lines = [_line(poses, i) for i in range(5)]
    (tmp_path / "p.txt").write_text("\n".join(mutate(lines)) + "\n")
    with pytest.raises(kitti.KittiFormatError, match=message):
        kitti.read_poses(tmp_path / "p.txt")


def test_missing_files(tmp_path):
    with pytest.raises(kitti.KittiFormatError, match="pose file not found"):
        kitti.read_poses(tmp_path / "nope.txt")
    with pytest.raises(kitti.KittiFormatError, match="sequence folder not found"):
        kitti.open_sequence(tmp_path, "07")
    with pytest.raises(kitti.KittiFormatError, match="not found .*KITTI odometry root"):
        kitti.list_sequences(tmp_path)


def test_count_mismatch_names_both(tmp_path):
    _make_sequence(tmp_path, n=5)
    kitti.write_poses(tmp_path / "poses" / "00.txt", _poses(4))
    with pytest.raises(kitti.KittiFormatError, match=r"00\.txt: 4 pose lines but 5 images in .*image_0"):
        kitti.open_sequence(tmp_path, "00")


def test_gap_in_image_names(tmp_path):
    seq = _make_sequence(tmp_path, n=5)
    (seq / "image_0" / "000002.png").unlink()
    with pytest.raises(kitti.KittiFormatError, match=r"000002\.png is missing"):
        kitti.open_sequence(tmp_path, "00")


def test_times_mismatch(tmp_path):
    seq = _make_sequence(tmp_path, n=5)
    kitti.write_times(seq / "times.txt", 3)
    with pytest.raises(kitti.KittiFormatError, match=r"times\.txt: 3 timestamps but 5 images"):
        kitti.open_sequence(tmp_path, "00")


def test_bad_calib(tmp_path):
    (tmp_path / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(kitti.KittiFormatError, match=r"calib\.txt:1: P0 needs 12 finite numbers"):
        kitti.read_calib(tmp_path / "calib.txt")
    (tmp_path / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(kitti.KittiFormatError, match="missing P1, P2, P3"):
        kitti.read_calib(tmp_path / "calib.txt")


def test_corrupt_and_truncated_png(tmp_path):
    seq = _make_sequence(tmp_path, n=3, size=(64, 48))
    path = seq / "image_0" / "000001.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(kitti.KittiFormatError, match=r"000001\.png: truncated PNG"):
        kitti.read_image(path)
    path.write_bytes(b"not a png at all")
    with pytest.raises(kitti.KittiFormatError, match=r"000001\.png: not a PNG"):
        kitti.read_image(path)
    # Valid framing, scrambled image data: the decoder rejects it.
    corrupt = bytearray(data)
    idat = corrupt.find(b"IDAT")
    corrupt[idat + 4 : idat + 24] = b"\xff" * 20
    path.write_bytes(bytes(corrupt))
    with pytest.raises(kitti.KittiFormatError, match=r"000001\.png: corrupt PNG"):
        kitti.read_image(path)


def test_atomic_writes_leave_no_temp_files(tmp_path):
    kitti.write_poses(tmp_path / "p.txt", _poses(3))
    kitti.write_image(tmp_path / "a.png", np.zeros((4, 4), np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "p.txt"]


@pytest.mark.timeout(120)  # the fault was a spin of minutes; the refusal is at read time
def test_an_overflowing_pose_value_is_refused_naming_its_file_and_line(tmp_path, capsys):
    """Fault: a translation of 1e308 made `eval --results` spin for minutes in the ATE alignment.
    Now read_poses refuses |value| > 1e12 naming the file and line, before any scoring."""
    gt, results = tmp_path / "gt", tmp_path / "results"
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 2, 3] = np.arange(20.0)
    kitti.write_poses(gt / "09.txt", poses)
    lines = (gt / "09.txt").read_text().splitlines()
    lines[2] = " ".join(["1", "0", "0", "1e308", "0", "1", "0", "0", "0", "0", "1", "0"])
    (results / "09.txt").parent.mkdir()
    (results / "09.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(kitti.KittiFormatError, match=r"09\.txt:3: value 1e\+308 is out of range"):
        kitti.read_poses(results / "09.txt")
    assert cli.main(["eval", "--results", str(results), "--gt-poses", str(gt)]) == 2
    one_line_error(capsys, "results/09.txt:3: value 1e+308 is out of range")
    assert not (results / "eval").exists(), "refused before anything was scored or written"
