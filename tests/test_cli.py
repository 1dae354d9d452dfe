"""The thin CLI: synth → prepare on the real code path, and one-line errors for bad input."""

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import one_line_error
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


def test_cli_reports_errors_in_one_line(capsys, tmp_path):
    assert cli.main(["train", "--config", str(tmp_path / "missing.py")]) == 2
    assert "vocal-jax: error:" in capsys.readouterr().err
    assert cli.main(["train", "--set", "train.steps=x", "--out", str(tmp_path / "r")]) == 2
    assert "train.steps expects int" in capsys.readouterr().err


def test_prepare_with_a_config_writes_the_window_that_config_trains_on(tmp_path, capsys):
    """`prepare --config` caches exactly what `train` of that config reads, so training finds it cached."""
    import json

    from vocal_jax import config as config_lib
    from vocal_jax.flow import FlowWindow

    root = tmp_path / "data"
    assert cli.main(["synth", "--out", str(root), "--sequences", "00", "01", "--frames", "5", "--size", "320x120", "--no-progress"]) == 0
    sets = [f"data.root={root}", f"data.cache={tmp_path / 'c'}", "data.synthetic.enabled=False", "data.train_sequences=00",
            "data.val_sequences=01", "data.test_sequences=01", "data.crop=96"]
    argv = ["prepare", "--config", "synthetic:runlocal", "--workers", "1", "--no-progress"] + [a for s in sets for a in ("--set", s)]
    assert cli.main(argv) == 0
    cfg = config_lib.load_config("synthetic:runlocal")
    config_lib.apply_overrides(cfg, sets)
    window = config_lib.flow_window(cfg)
    assert (window.mode, window.crop, window.size) == ("crop_resize", 96, 32)
    for name in ("00", "01"):
        manifest = json.loads((tmp_path / "c" / name / "manifest.json").read_text())
        assert FlowWindow(**manifest["window"]) == window
    assert cli.main(argv) == 0 and "00: cached" in capsys.readouterr().out
    assert cli.main(["prepare", "--config", "synthetic:runlocal", "--mode", "crop"]) == 2
    assert "come from the config" in capsys.readouterr().err


def test_synth_world_options_and_their_errors(tmp_path, capsys):
    import json

    root = tmp_path / "d"
    argv = ["synth", "--out", str(root), "--sequences", "00", "--frames", "3", "--size", "200x80", "--no-progress", "--world", "suburb", "--drives", "kitti"]
    assert cli.main([*argv, "--noise", "2"]) == 0
    made = json.loads((root / "sequences" / "00" / "world.json").read_text())
    assert (made["family"], made["drives"]) == ("suburb", "kitti")
    # A camera option replaces the family's camera; the options not given are off.
    assert made["camera"] == {"exposure": 0.0, "vignette": 0.0, "noise": 2.0, "shutter": 0.0, "distortion": [0.0, 0.0]}
    assert cli.main(["synth", "--out", str(tmp_path / "e"), "--world", "mars"]) == 2
    assert "unknown world family 'mars' (known: street, downtown, suburb, parking, countryside, highway, textured)" in capsys.readouterr().err
    assert cli.main(["synth", "--out", str(tmp_path / "e"), "--shutter", "0.2"]) == 2
    assert "shutter" in capsys.readouterr().err
    assert cli.main(["sweep", "--fractions", "0.5", "--variety", "1"]) == 2
    assert "give one of --fractions" in capsys.readouterr().err
    assert cli.main(["train", "--set", "data.synthetic.worlds=00=mars", "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "data.synthetic.worlds: unknown world family 'mars'" in capsys.readouterr().err


# Each value the validator refuses (vocal_jax.config.validate), with the words its message must hold.
INVALID = [
    ("train.steps=True", "train.steps expects int"),
    ("train.learning_rate=1e400", "finite number"),
    ("data.train_sequences=00,x1", "digit strings like '00'"),
    ("data.train_sequences=()", "data.train_sequences is empty"),
    ("data.train_fraction=1.5", "train_fraction must be in (0, 1]"),
    ("data.mirror=2.0", "data.mirror is a probability"),
    ("data.speed_scale=0.5", "data.speed_scale is a factor"),
    ("data.flow_dropout=-0.1", "data.flow_dropout is a probability"),
    ("data.road_shortfall=1.5", "data.road_shortfall is a probability"),
    ("data.flow_mode=warp", "data.flow_mode must be one of"),
    ("data.flow_mode=crop", "model.input_size (32) must equal data.crop (112)"),
    ("model.dtype=float16", "model.dtype must be one of"),
    ("train.batch_size=0", "train.batch_size must be positive"),
    ("train.batch_size=1", "train.batch_size must be at least 2"),
    ("loss.temperature=0.0", "loss.temperature must be > 0"),
    ("data.crop=0", "data.crop must be ≥ 1"),
    ("data.crop_below=-8", "data.crop_below must be ≥ 0"),
    ("model.bn_momentum=1.0", "model.bn_momentum must be in [0, 1)"),
    ("model.decoder=(8, 0)", "model.decoder must be a sequence of positive layer widths"),
    ("model.stage_sizes=(2, 0)", "model.stage_sizes must be a sequence of positive block counts"),
    ("data.synthetic.size=big", "WIDTHxHEIGHT"),
    ("data.synthetic.frames=1", "data.synthetic.frames must be at least 2"),
    ("data.synthetic.drives=fast", "data.synthetic.drives must be 'random' or 'kitti'"),
    ("data.synthetic.worlds=00=moon", "data.synthetic.worlds"),
]


@pytest.mark.parametrize("command", ["prepare", "train", "sweep"])
@pytest.mark.parametrize("override, message", INVALID)
def test_every_command_refuses_every_invalid_value_in_one_line(command, override, message, tmp_path, capsys):
    """Fault: config validation ran only inside the training loop, so `prepare --set …` with an
    invalid value ended in a traceback. Every command that loads a config validates it first."""
    if command == "sweep" and override.startswith("data.train_fraction"):
        pytest.skip("the sweep sets data.train_fraction itself")
    extra = {"prepare": ["--data", str(tmp_path / "d")], "train": ["--out", str(tmp_path / "run")], "sweep": ["--fractions", "0.5", "--out", str(tmp_path / "sw")]}
    argv = [command, "--config", "synthetic:runlocal", "--set", override, *extra[command], "--no-progress"]
    assert cli.main(argv) == 2
    one_line_error(capsys, message)
    assert not (tmp_path / "d").exists() and not (tmp_path / "run").exists() and not (tmp_path / "sw").exists()


def test_prepare_kitti_with_a_crop_window_of_another_size_is_one_line(tmp_path, capsys):
    """The reported case: `prepare --config kitti --set data.flow_mode=crop --set model.input_size=64`."""
    (tmp_path / "kitti").mkdir()
    argv = ["prepare", "--config", "kitti", "--set", f"data.root={tmp_path / 'kitti'}", "--set", "data.flow_mode=crop", "--set", "model.input_size=64"]
    assert cli.main(argv) == 2
    one_line_error(capsys, "model.input_size (64) must equal data.crop (224)")


def test_a_changed_synthetic_seed_renders_new_frames(tmp_path, monkeypatch):
    """Fault: the data root of a synthetic config depends only on data.synthetic.name, and the
    on-disk sequences were reused when their frame count and family matched, so
    `--set data.synthetic.seed=7` trained on the seed-0 frames (the same scenario through
    `vocal-jax train` twice failed on c7c49de: every world.json still said seed 0). Every
    setting that draws a sequence is in its world.json, compared whole: here through the data
    preparation `train` runs (config → render options → renders → flow cache)."""
    from vocal_jax import config as config_lib
    from vocal_jax import loop

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    root = tmp_path / "cache" / "vocal-jax" / "synthetic-runlocal" / "data"
    frames = {}
    for seed in (0, 7):
        cfg = cli.load_experiment("synthetic:runlocal", [f"data.synthetic.seed={seed}", "data.synthetic.frames=6"])
        names = tuple(dict.fromkeys([*cfg.data.train_sequences, *cfg.data.val_sequences, *cfg.data.test_sequences]))
        loop.prepare_data(Path(cfg.data.root), Path(cfg.data.cache), names, synthetic=loop.render_options(cfg),
                          window=config_lib.flow_window(cfg), workers=1, progress=False)
        for name in names:
            assert json.loads((root / "sequences" / name / "world.json").read_text())["seed"] == seed
        frames[seed] = (root / "sequences" / "00" / "image_0" / "000005.png").read_bytes()
    assert frames[0] != frames[7]



def test_an_eval_step_that_is_not_a_number_is_a_usage_error(tmp_path, capsys):
    """`eval --step abc` is an argparse usage error (exit 2), not a traceback."""
    assert cli.main(["eval", str(tmp_path), "--step", "abc"]) == 2
    err = capsys.readouterr().err
    assert "expected best, latest or a step number; got 'abc'" in err and "Traceback" not in err


def test_a_sweep_of_more_worlds_than_training_sequences_is_a_usage_error_before_any_training(tmp_path, capsys):
    argv = ["sweep", "--config", "synthetic:runlocal", "--variety", "1", "4", "--out", str(tmp_path / "sweep"), "--no-progress"]
    assert cli.main(argv) == 2
    assert "--variety counts must be between 1 and the config's" in capsys.readouterr().err
    assert not (tmp_path / "sweep").exists()
