"""Configs as code (vocal_jax.config): built-in configs, ``--set`` overrides, validation messages, path resolution."""

from __future__ import annotations

from pathlib import Path

import ml_collections
import pytest

from tests.conftest import one_line_error
from vocal_jax import cli
from vocal_jax import config as config_lib


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.stepz=3"], r"unknown key 'train.stepz' \(known here: .*steps"),
        (["nope.steps=3"], r"unknown key 'nope'"),
        (["train.steps=many"], r"train.steps expects int, got 'many'"),
        (["train.steps"], r"expected KEY=VALUE"),
        (["data.synthetic.enabled=maybe"], r"expects True or False"),
        (["data.train_sequences=00,x1"], r"digit strings like '00'.*; got 'x1'"),
        (["data.train_sequences=00,01@0"], r"or '00@2' for every second frame.*; got '01@0'"),
        (["train.batch_size=7"], r"train.batch_size = 7 is not divisible by the 2 devices"),
        (["data.synthetic.enabled=False", "data.root=/no/such/folder"], r"data.root '/no/such/folder': folder not found"),
        (["data.synthetic.enabled=False", "data.root="], r"data.root is empty"),
        (["data.flow_mode=crop", "data.flow_scale=1", "model.input_size=64"], r"model.input_size \(64\) must equal data.crop \(352\)"),
        (["data.flow_mode=crop", "model.input_size=352"], r"data.flow_scale / model.input_size: the crop mode feeds the network full-resolution flow"),
        (["data.train_fraction=1.5"], r"train_fraction must be in \(0, 1\]"),
        (["data.synthetic.size=big"], r"WIDTHxHEIGHT"),
    ],
)
def test_bad_config_messages(overrides, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        cfg = config_lib.load_config("synthetic")
        config_lib.apply_overrides(cfg, overrides)
        config_lib.validate(cfg)
        config_lib.check_devices(cfg, device_count=2)


def test_overrides_parse_literals_sequences_and_text():
    cfg = config_lib.load_config("synthetic")
    config_lib.apply_overrides(
        cfg,
        [
            "data.train_sequences=00,02",  # a comma string sets a sequence of text
            "data.test_sequences=('03', '04')",  # a tuple literal
            "data.val_sequences=07",  # one item
            "data.synthetic.name=00",  # text stays text, not the int 0
            "model.decoder=(8, 4)",
            "train.learning_rate=1e-3",
            "train.steps=500",
            "data.synthetic.enabled=False",
        ],
    )
    assert cfg.data.train_sequences == ("00", "02") and isinstance(cfg.data.train_sequences, tuple)
    assert cfg.data.test_sequences == ("03", "04")
    assert cfg.data.val_sequences == ("07",)
    assert cfg.data.synthetic.name == "00" and isinstance(cfg.data.synthetic.name, str)
    assert cfg.model.decoder == (8, 4)
    assert cfg.train.learning_rate == 1e-3 and cfg.train.steps == 500
    assert cfg.data.synthetic.enabled is False
    config_lib.apply_overrides(cfg, ["data.synthetic.enabled=true"])  # lower case, as JSON and shells write it
    assert cfg.data.synthetic.enabled is True
    config_lib.apply_overrides(cfg, ["data.synthetic.enabled=false"])
    assert cfg.data.synthetic.enabled is False
    with pytest.raises(config_lib.ConfigError, match=r"model.decoder expects a sequence of int"):
        config_lib.apply_overrides(cfg, ["model.decoder=a,b"])


def test_built_in_configs_and_their_runlocal_variants():
    kitti = config_lib.load_config("kitti")
    # The paper's setting (docs/conventions.md §1, §3, §5), written out here, not read from vocal_jax.paper.
    assert kitti.data.train_sequences == ("00", "02", "08", "09")
    assert kitti.data.test_sequences == ("03", "04", "05", "06", "07", "10")
    assert (kitti.data.flow_mode, kitti.data.crop, kitti.model.input_size) == ("crop", 224, 224)
    assert kitti.data.equalize == 0.0 and config_lib.flow_window(kitti).equalize == 0.0  # the frames as they are
    config_lib.apply_overrides(kitti, ["data.equalize=4"])
    assert config_lib.flow_window(kitti).equalize == 4.0
    kitti.data.equalize = 0.0
    assert (kitti.loss.temperature, kitti.loss.weight, kitti.loss.augment_sigma) == (2.0, 2.0, 0.05)
    assert config_lib.loss_weights(kitti) == 2.0  # one λ for every head, the paper's
    config_lib.apply_overrides(kitti, ["loss.head_weights=(2, 2, 0.5, 2, 2, 2)"])
    assert config_lib.loss_weights(kitti) == (2.0, 2.0, 0.5, 2.0, 2.0, 2.0)
    kitti.loss.head_weights = ()
    assert (kitti.model.width, tuple(kitti.model.decoder), kitti.model.bn_momentum) == (64, (256, 128), 0.9)
    assert tuple(kitti.model.stage_sizes) == (2, 2, 2, 2)  # ResNet-18 (§4)
    synthetic = config_lib.load_config(None)  # the default
    assert synthetic.data.synthetic.enabled and synthetic.data.synthetic.name == "synthetic-v2"
    # Trained on street, downtown, suburb and highway; tested on two of those and on two families never seen.
    from vocal_jax.synth.worlds import parse_worlds

    worlds = parse_worlds(synthetic.data.synthetic.worlds, ())
    seen = {worlds[n] for n in synthetic.data.train_sequences}
    assert seen == {"street", "downtown", "suburb", "highway"}
    assert {worlds[n] in seen for n in synthetic.data.test_sequences} == {True, False}
    with pytest.raises(config_lib.ConfigError, match="data.synthetic.drives must be 'random' or 'kitti'"):
        config_lib.validate(config_lib.apply_overrides(config_lib.load_config(None), ["data.synthetic.drives=fast"]))
    for name in ("synthetic", "kitti"):
        full, small = config_lib.load_config(name), config_lib.load_config(f"{name}:runlocal")
        assert small.train.steps < full.train.steps and small.model.input_size < full.model.input_size
        with pytest.raises(AttributeError):
            small.new_key = 1  # locked: a typo cannot add a key
    # The default cuts the centre 352 window at half resolution and trains 900 steps; the narrow
    # variant differs from it in its window (the centre 224 crop at full resolution), its drives'
    # name (the training drives are rendered as the window) and its 800 steps only: the rest is
    # what its figures were measured with.
    assert (synthetic.data.crop, synthetic.model.input_size, config_lib.flow_window(synthetic).scale) == (352, 64, 2)
    assert synthetic.train.steps == 900
    narrow = config_lib.load_config("synthetic:narrow")
    config_lib.validate(narrow)
    assert (narrow.data.crop, narrow.model.input_size, narrow.data.synthetic.name, narrow.train.steps) == (224, 64, "synthetic-v2-narrow", 800)
    assert config_lib.flow_window(narrow).equalize == config_lib.flow_window(synthetic).equalize == 4.0
    assert config_lib.flow_window(narrow).scale == 1
    narrow.data.crop, narrow.data.synthetic.name, narrow.data.flow_scale = synthetic.data.crop, synthetic.data.synthetic.name, synthetic.data.flow_scale
    narrow.train.steps = synthetic.train.steps
    assert narrow.to_dict() == synthetic.to_dict()
    worlds = config_lib.load_config("synthetic_worlds")  # the default's window and drives, its own larger data
    config_lib.validate(worlds)
    assert config_lib.flow_window(worlds) == config_lib.flow_window(synthetic)
    assert (worlds.data.synthetic.drives, worlds.data.synthetic.frames, worlds.train.steps) == ("random", 800, 3000)
    with pytest.raises(config_lib.ConfigError, match=r"unknown variant 'fast' \(known: runlocal, narrow\)"):
        config_lib.load_config("synthetic:fast")
    with pytest.raises(config_lib.ConfigError, match="no built-in config named 'nope'"):
        config_lib.load_config("nope")


def test_load_config_from_a_file(tmp_path: Path):
    path = tmp_path / "mine.py"
    path.write_text(
        "from vocal_jax.config import base_config\n"
        "def get_config(arg=None):\n"
        "    c = base_config()\n"
        "    c.train.steps = 7 if arg == 'short' else 70\n"
        "    return c\n"
    )
    assert config_lib.load_config(path).train.steps == 70
    assert config_lib.load_config(f"{path}:short").train.steps == 7
    (tmp_path / "bad.py").write_text("x = 1\n")
    with pytest.raises(config_lib.ConfigError, match="must define get_config"):
        config_lib.load_config(tmp_path / "bad.py")


def test_resolve_paths_fills_synthetic_paths_under_xdg_cache_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    cfg = config_lib.resolve_paths(config_lib.load_config("synthetic"))
    assert cfg.data.root == str(tmp_path / "xdg" / "vocal-jax" / "synthetic-v2" / "data")
    assert cfg.data.cache == str(tmp_path / "xdg" / "vocal-jax" / "synthetic-v2" / "flow")
    small = config_lib.resolve_paths(config_lib.load_config("synthetic:runlocal"))
    assert small.data.root == str(tmp_path / "xdg" / "vocal-jax" / "synthetic-runlocal" / "data")
    # Given paths are kept; real data gets its cache inside the root.
    kitti = config_lib.load_config("kitti")
    config_lib.apply_overrides(kitti, [f"data.root={tmp_path / 'kitti'}"])
    assert config_lib.resolve_paths(kitti).data.cache == str(tmp_path / "kitti" / "flow_cache")
    mine = config_lib.load_config("synthetic")
    config_lib.apply_overrides(mine, [f"data.root={tmp_path / 'r'}", f"data.cache={tmp_path / 'c'}"])
    config_lib.resolve_paths(mine)
    assert (mine.data.root, mine.data.cache) == (str(tmp_path / "r"), str(tmp_path / "c"))


def test_to_json_is_stable_and_round_trips():
    cfg = config_lib.load_config("synthetic:runlocal")
    text = config_lib.to_json(cfg)
    assert text == config_lib.to_json(config_lib.load_config("synthetic:runlocal"))
    back = ml_collections.ConfigDict(__import__("json").loads(text))
    assert back.data.train_sequences == ["00", "01"] and back.train.steps == cfg.train.steps
    assert config_lib.parse_size("1241x376") == (1241, 376)


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.steps=True", "train.steps expects int, got 'True'"),
        ("seed=False", "seed expects int, got 'False'"),
        ("train.learning_rate=1e400", "train.learning_rate expects a finite number"),
        ("loss.temperature=0.0", "loss.temperature must be > 0"),
        ("loss.temperature=-1.0", "loss.temperature must be > 0"),
        ("loss.weight=-2", "loss.weight must be ≥ 0"),
        ("data.equalize=-1", "data.equalize must be ≥ 0"),
        ("data.flow_scale=0", "data.flow_scale must be ≥ 1"),
        ("loss.head_weights=(2, 2, 0.5, 2, 2)", "loss.head_weights must be empty or six numbers ≥ 0"),
        ("loss.head_weights=(2, 2, -0.5, 2, 2, 2)", "loss.head_weights must be empty or six numbers ≥ 0"),
        ("data.val_sequences=1.5", "write --set data.val_sequences=00,02 or --set 'data.val_sequences=[\"00\", \"02\"]'"),
    ],
)
def test_nonsense_values_are_refused_in_one_line_naming_the_key(override, message, tmp_path, capsys):
    """Fault: bools for ints (bool is an int in Python), an infinite learning rate and a zero or
    negative temperature were accepted (a zero one ended in a JAX traceback). Now each is one
    line naming the key (and what to write)."""
    assert cli.main(["train", "--set", override, "--out", str(tmp_path / "run")]) == 2
    one_line_error(capsys, message)


def test_a_number_for_a_sequence_list_is_its_name():
    """`data.val_sequences=10` said `expects a sequence of str, got (10,)`; digits are now the name."""
    cfg = config_lib.load_config("synthetic")
    config_lib.apply_overrides(cfg, ["data.val_sequences=10", "data.train_sequences=10,11"])
    assert cfg.data.val_sequences == ("10",) and cfg.data.train_sequences == ("10", "11")


def test_built_in_config_names_win_over_same_named_files_and_folders(tmp_path, monkeypatch):
    """Fault: after `synth --out synthetic`, a plain `train` said `synthetic: config file not found`
    (a folder `kitti` broke kitti:runlocal; a file `synthetic` gave an AttributeError). Now a
    built-in name wins unless the argument ends in .py or holds a path separator."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "synthetic" / "sequences").mkdir(parents=True)
    (tmp_path / "kitti").mkdir()
    assert config_lib.load_config(None).data.synthetic.enabled
    assert config_lib.load_config("kitti:runlocal").data.root == ""
    (tmp_path / "other").mkdir()
    monkeypatch.chdir(tmp_path / "other")
    Path("synthetic").write_text("from vocal_jax.configs.kitti import get_config\n")
    assert config_lib.load_config("synthetic").data.synthetic.enabled, "the built-in, not the file"
    assert not config_lib.load_config("./synthetic").data.synthetic.enabled, "./ names the file"
