"""bin/prepare_kitti.sh on zips laid out like KITTI's official downloads."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

from tests.conftest import make_toy_sequence
from vocal_jax.data import kitti

SCRIPT = Path(__file__).resolve().parents[1] / "bin" / "prepare_kitti.sh"


def _zip(path: Path, root: Path, members: list[Path]) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for m in members:
            z.write(m, "dataset/" + str(m.relative_to(root)))
    return path


def _kitti_zips(tmp_path: Path) -> list[Path]:
    src = tmp_path / "src"
    for name in ("00", "01"):
        make_toy_sequence(src, name, frames=4, width=64, height=32)
    images = sorted(src.glob("sequences/*/image_0/*.png"))
    calib = sorted(src.glob("sequences/*/calib.txt")) + sorted(src.glob("sequences/*/times.txt"))
    poses = sorted(src.glob("poses/*.txt"))
    return [
        _zip(tmp_path / "data_odometry_gray.zip", src, images),
        _zip(tmp_path / "data_odometry_calib.zip", src, calib),
        _zip(tmp_path / "data_odometry_poses.zip", src, poses),
    ]


def _run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHON=sys.executable)
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=120)


def test_unpacks_and_validates(tmp_path):
    zips = _kitti_zips(tmp_path)
    root = tmp_path / "kitti"
    r = _run(str(root), *map(str, zips))
    assert r.returncode == 0, r.stderr
    assert "2 of 2 sequences with ground truth are valid" in r.stdout
    seq = kitti.open_sequence(root, "01")
    assert len(seq) == 4 and seq.poses.shape == (4, 4, 4)
    assert not list(root.glob(".unpack*"))


def test_missing_and_broken_downloads_are_named(tmp_path):
    gray, calib, poses = _kitti_zips(tmp_path)
    r = _run(str(tmp_path / "k"), str(gray), str(calib))
    assert r.returncode == 1 and "missing poses (data_odometry_poses.zip)" in r.stderr
    broken = tmp_path / "data_odometry_poses_partial.zip"
    broken.write_bytes(poses.read_bytes()[:50])
    r = _run(str(tmp_path / "k"), str(gray), str(calib), str(broken))
    assert r.returncode == 1 and "not a readable zip file" in r.stderr
    r = _run(str(tmp_path / "k"), str(tmp_path / "nope.zip"))
    assert r.returncode == 1 and "nope.zip: file not found" in r.stderr
