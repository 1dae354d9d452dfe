"""The thin CLI: synth → prepare on the real code path, and one-line errors for bad input."""

import numpy as np

from vocal_jax import cli, geometry
from vocal_jax.data import cache, kitti


def test_synth_then_prepare(tmp_path, capsys):
    root, flow = tmp_path / "data", tmp_path / "flow"
    assert cli.main(["synth", "--out", str(root), "--sequences", "00", "01", "--frames", "6", "--size", "320x120"]) == 0
    seq = kitti.open_sequence(root, "01")
    assert len(seq) == 6 and kitti.read_image(seq.images[0]).shape == (120, 320)
    assert cli.main(["prepare", "--data", str(root), "--cache", str(flow), "--workers", "1", "--mode", "crop_resize", "--crop", "96", "--size", "32"]) == 0
    assert "00: computed" in capsys.readouterr().out
    flows, labels = cache.load_sequence(flow, "01")
    assert flows.shape == (5, 32, 32, 2)
    np.testing.assert_allclose(labels, geometry.relative_6dof(seq.poses))


def test_synth_replays_a_pose_file(tmp_path):
    poses = geometry.chain(geometry.se3_from_6dof(np.tile([0.0, 0.0, 0.8, 0.0, 0.01, 0.0], (4, 1))))
    kitti.write_poses(tmp_path / "path.txt", poses)
    assert cli.main(["synth", "--out", str(tmp_path / "d"), "--poses", str(tmp_path / "path.txt"), "--sequences", "07", "--size", "200x80"]) == 0
    np.testing.assert_allclose(kitti.open_sequence(tmp_path / "d", "07").poses, poses, atol=1e-8)


def test_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert cli.main(["synth", "--out", str(tmp_path / "d"), "--poses", str(tmp_path / "bad.txt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vocal-jax: error: ") and "bad.txt:1: expected 12 numbers" in err and "Traceback" not in err
    assert cli.main(["prepare", "--data", str(tmp_path / "nowhere"), "--cache", str(tmp_path / "c")]) == 2
    assert "not found" in capsys.readouterr().err
