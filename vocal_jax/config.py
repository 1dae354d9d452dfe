"""Experiment configuration: configs as code, ``--set`` overrides, validation before any work.

A config is a Python file with ``get_config() -> ml_collections.ConfigDict`` (``configs/*.py``;
installed as ``vocal_jax.configs``). It is read once, at the top of each command: the CLI
loads and validates it; :func:`vocal_jax.loop.train_and_evaluate` and
:func:`vocal_jax.predict.load_run` read it at their top (with
:func:`vocal_jax.state.build_model`, which turns it into the model and optimizer), and
everything below them receives plain values, never the config object.

Overrides ``KEY=VALUE`` use dotted keys (``train.steps=500``). VALUE is a Python literal
(``3``, ``1e-3``, ``'00'``, ``('00', '02')``); anything that is not a literal is a string, and a
comma-separated string sets a sequence (``data.train_sequences=00,02``; digits are names there,
so ``data.val_sequences=10`` means ``("10",)``); a bool key also takes ``true`` and ``false``.
Unknown keys, values of the wrong type (a bool for a number, too), non-finite numbers and
out-of-range values are refused with a message naming the key and what to write.
"""

from __future__ import annotations

import ast
import importlib
import importlib.machinery
import importlib.util
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections

from vocal_jax import DOF_NAMES, paper
from vocal_jax.data.kitti import KittiFormatError, split_skip
from vocal_jax.data.augmentations import MAX_SPEED_SCALE
from vocal_jax.flow import FLOW_MARGIN, FLOW_MODES, FlowWindow
from vocal_jax.synth.worlds import parse_worlds

DEFAULT_CONFIG = "synthetic"
DTYPES = ("float32", "bfloat16")


class ConfigError(ValueError):
    """A configuration file, override or value is invalid; the message names it."""


def base_config() -> ml_collections.ConfigDict:
    """Every key a config has, with the paper's values where the paper gives them.

    The experiment configs (``configs/*.py``) start from this and change what differs, so all
    of them share one schema: ``--set`` can reach the same keys in every experiment.
    """
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data = ml_collections.ConfigDict(
        dict(
            root="",  # KITTI-layout root (synthetic: filled in from the user cache)
            cache="",  # flow cache (default: ROOT/flow_cache, or the user cache for synthetic)
            train_sequences=paper.TRAIN_SEQUENCES,  # docs/conventions.md §1
            test_sequences=paper.TEST_SEQUENCES,
            val_sequences=("05",),  # periodic validation and the "best" checkpoint
            train_fraction=1.0,  # the nested data-scale subset
            flow_mode="crop",  # docs/conventions.md §3: the centre window
            crop=paper.CROP_SIZE,
            flow_margin=FLOW_MARGIN,  # px of context around the window that Farneback sees (docs/conventions.md §3)
            crop_below=0,  # source rows the window reaches below the centre square (docs/conventions.md §3)
            equalize=0.0,  # CLAHE clip limit of the frames before Farneback (docs/conventions.md §3); 0: none, the paper's
            flow_scale=1,  # Farneback at 1/flow_scale of the frames' resolution (crop_resize, resize; §3); 1: full, the paper's
            prepare_workers=max(1, min(8, os.cpu_count() or 1)),
            loader_workers=4,  # grain worker processes (0: in the training process)
            mirror=0.0,  # probability of a left–right mirrored training pair (docs/conventions.md §9)
            speed_scale=1.0,  # r: each training pair's flow and motion × a factor in [1/r, r] (§9); 1: off
            flow_dropout=0.0,  # probability of a training pair's flow zeroed on random blobs (§9)
            road_shortfall=0.0,  # probability of a training pair's lowest rows read short, as a real road's (§9)
            # worlds: "NN=family" entries (vocal_jax/synth/worlds.py; unlisted sequences: "street");
            # drives: the motion prior, "random" or "kitti" (vocal_jax/synth/paths.py).
            synthetic=ml_collections.ConfigDict(dict(enabled=False, name="", frames=0, size="1241x376", seed=0, worlds=(), drives="random")),
        )
    )
    c.model = ml_collections.ConfigDict(
        dict(
            width=paper.WIDTH, stage_sizes=paper.STAGE_SIZES, input_size=paper.CROP_SIZE, decoder=paper.DECODER, dtype="float32", bn_momentum=0.9
        )
    )
    c.loss = ml_collections.ConfigDict(
        # head_weights: () gives every head λ = weight (the paper); six numbers (x, y, z, roll,
        # pitch, yaw) give each head its own λ instead (docs/conventions.md §5).
        dict(temperature=paper.TEMPERATURE, weight=paper.L1_WEIGHT, head_weights=(), augment_sigma=paper.AUGMENT_SIGMA)
    )
    c.train = ml_collections.ConfigDict(
        dict(
            steps=30_000,
            batch_size=64,  # global, over all devices and processes
            learning_rate=1e-3,
            warmup_steps=1_000,
            weight_decay=1e-4,
            grad_clip=1.0,  # per head; 0 turns clipping off
            checkpoint_every=1_000,
            log_every=50,
            eval_every=2_000,
            keep_checkpoints=3,  # the last N, plus the best by validation loss
            val_pairs=1_024,  # validation pairs, spread over the validation sequences
            pca_fit_pairs=2_048,  # training pairs that fit the ranking's principal directions (validation and eval)
        )
    )
    c.eval = ml_collections.ConfigDict(dict(batch_size=64))
    return c


def _is_path(name: str) -> bool:
    """A config argument names a file when it ends in ``.py`` or holds a path separator."""
    return name.endswith(".py") or os.sep in name or bool(os.altsep and os.altsep in name)


def _builtin(name: str) -> bool:
    return name.isidentifier() and importlib.util.find_spec(f"vocal_jax.configs.{name}") is not None


def load_config(name: str | os.PathLike | None = None) -> ml_collections.ConfigDict:
    """Load a config by built-in name (``"synthetic"``, ``"kitti"``) or by file path.

    ``NAME_OR_PATH:ARG`` passes ARG to ``get_config(ARG)`` (big_vision style), e.g.
    ``kitti:runlocal`` for the small smoke-test variant. A built-in name wins over a file or
    folder of the same name in the working directory (``vocal-jax synth --out synthetic``
    makes one); ``./synthetic`` or ``synthetic.py`` names the file.

    Returns:
      The locked ConfigDict (unknown keys cannot be added).
    """
    name = str(name or DEFAULT_CONFIG)
    name, _, arg = name.partition(":")
    path = Path(name)
    builtin = not _is_path(name) and _builtin(name)
    if builtin:
        module = importlib.import_module(f"vocal_jax.configs.{name}")
    elif _is_path(name) or path.is_file():
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found" + (" (it is a folder)" if path.is_dir() else ""))
        # An explicit source loader: spec_from_file_location() gives no loader for a file
        # whose name does not end in .py.
        loader = importlib.machinery.SourceFileLoader(f"vocal_config_{path.stem}", str(path))
        module = importlib.util.module_from_spec(importlib.util.spec_from_loader(loader.name, loader))
        try:
            loader.exec_module(module)
        except Exception as e:
            raise ConfigError(f"{path}: failed to load: {type(e).__name__}: {e}") from e
    else:
        raise ConfigError(f"no built-in config named {name!r} (built-in: synthetic, synthetic_worlds, kitti; or give a path to a .py file)")
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{name}: a config file must define get_config()")
    try:
        config = module.get_config(arg) if arg else module.get_config()
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{name}: get_config({arg!r}) failed: {e}") from None
    except Exception as e:
        if builtin:
            raise
        raise ConfigError(f"{name}: get_config({arg!r}) failed: {type(e).__name__}: {e}") from None
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{name}: get_config() must return an ml_collections.ConfigDict; got {type(config).__name__}")
    config.lock()
    return config


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _sequence_value(item: str, key: str, current: tuple | list, text: str, value: Any) -> list:
    """The list that ``--set KEY=TEXT`` means for a sequence-valued key (``value``: TEXT parsed)."""
    if current and isinstance(current[0], str):
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        if isinstance(value, (tuple, list)) and all(isinstance(v, str) for v in value):
            return list(value)
        numbers = value if isinstance(value, (tuple, list)) else [value]
        if numbers and all(isinstance(v, int) and not isinstance(v, bool) for v in numbers):
            # Sequence names are text: 10 or 10,11 parse as numbers, so take the words as written.
            words = [v.strip() for v in text.strip().strip("()[]").split(",") if v.strip()]
            if all(w.isdigit() for w in words):
                return words
        raise ConfigError(
            f"--set {item!r}: {key} expects a sequence of names like 00,02; got {text!r} "
            f"(write --set {key}=00,02 or --set '{key}=[\"00\", \"02\"]')"
        )
    value = list(value) if isinstance(value, (tuple, list)) else [value]
    if current:
        kind = type(current[0])
        if kind is float:  # 2 means 2.0 here, as it does for a float key
            value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value]
        if not all(isinstance(v, kind) and not (isinstance(v, bool) and kind is not bool) for v in value):
            raise ConfigError(f"--set {item!r}: {key} expects a sequence of {kind.__name__}, got {text!r}")
    return value


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> ml_collections.ConfigDict:
    """Apply ``KEY=VALUE`` overrides in place (see the module docstring for the syntax)."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. train.steps=500")
        *parents, leaf = key.split(".")
        node = config
        for i, part in enumerate(parents):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                raise ConfigError(f"--set {item!r}: unknown key {'.'.join(parents[: i + 1])!r}")
            node = node[part]
        if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
            options = ", ".join(sorted(node.keys())) if isinstance(node, ml_collections.ConfigDict) else ""
            raise ConfigError(f"--set {item!r}: unknown key {key!r}" + (f" (known here: {options})" if options else ""))
        current = node[leaf]
        value = _parse_value(text)
        if isinstance(current, (tuple, list)):
            value = type(current)(_sequence_value(item, key, current, text, value))
        elif isinstance(current, str) and not isinstance(value, str):
            value = text  # '00' or '2' meant as text
        elif isinstance(current, bool) and not isinstance(value, bool):
            word = text.strip().lower()  # true / false, as a shell user writes them, too
            if word not in ("true", "false"):
                raise ConfigError(f"--set {item!r}: {key} expects True or False, got {text!r}")
            value = word == "true"
        elif isinstance(current, (int, float)) and not isinstance(current, bool) and isinstance(value, bool):
            # bool is an int in Python: train.steps=True would otherwise pass as 1.
            raise ConfigError(f"--set {item!r}: {key} expects {type(current).__name__}, got {text!r}")
        elif isinstance(current, float) and isinstance(value, (int, float)) and not math.isfinite(value):
            raise ConfigError(f"--set {item!r}: {key} expects a finite number, got {text!r} (= {value})")
        try:
            node[leaf] = value
        except TypeError:
            raise ConfigError(f"--set {item!r}: {key} expects {type(current).__name__}, got {text!r}") from None
    return config


def _check_types(config: ml_collections.ConfigDict, schema: ml_collections.ConfigDict, prefix: str = "") -> None:
    """Refuse what the ConfigDict's own type check lets through: bools for ints, inf/nan floats."""
    for key, value in config.items():
        name, expected = f"{prefix}{key}", schema.get(key) if isinstance(schema, ml_collections.ConfigDict) else None
        if isinstance(value, ml_collections.ConfigDict):
            _check_types(value, expected, f"{name}.")
        elif isinstance(value, bool) and isinstance(expected, (int, float)) and not isinstance(expected, bool):
            raise ConfigError(f"{name} expects {type(expected).__name__}, got {value!r}")
        elif isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{name} must be a finite number; got {value}")


def validate(config: ml_collections.ConfigDict) -> None:
    """Check values and their consistency; raise :class:`ConfigError` naming the key.

    Every command that loads a config calls this before any work (``load_experiment`` in
    the CLI); what depends on the machine (the device count) is :func:`check_devices`'s.
    """
    c = config
    _check_types(c, base_config())
    names = list(c.data.train_sequences) + list(c.data.test_sequences) + list(c.data.val_sequences)
    for name in names:
        try:
            base = split_skip(name)[0] if isinstance(name, str) else ""
        except KittiFormatError:
            base = ""
        if not base.isdigit():
            raise ConfigError(f"data: sequence names are digit strings like '00', or '00@2' for every second frame (docs/conventions.md §11); got {name!r}")
    if not c.data.train_sequences:
        raise ConfigError("data.train_sequences is empty")
    if not 0.0 < c.data.train_fraction <= 1.0:
        raise ConfigError(f"data.train_fraction must be in (0, 1]; got {c.data.train_fraction}")
    if not 0.0 <= c.data.mirror <= 1.0:
        raise ConfigError(f"data.mirror is a probability in [0, 1]; got {c.data.mirror}")
    if not 1.0 <= c.data.speed_scale <= MAX_SPEED_SCALE:
        raise ConfigError(f"data.speed_scale is a factor r in [1, {MAX_SPEED_SCALE}] (1: off); got {c.data.speed_scale}")
    if not 0.0 <= c.data.flow_dropout <= 1.0:
        raise ConfigError(f"data.flow_dropout is a probability in [0, 1]; got {c.data.flow_dropout}")
    if not 0.0 <= c.data.road_shortfall <= 1.0:
        raise ConfigError(f"data.road_shortfall is a probability in [0, 1]; got {c.data.road_shortfall}")
    if c.data.flow_mode not in FLOW_MODES:
        raise ConfigError(f"data.flow_mode must be one of {FLOW_MODES}; got {c.data.flow_mode!r}")
    if c.data.flow_mode == "crop" and c.model.input_size != c.data.crop:
        raise ConfigError(f"model.input_size ({c.model.input_size}) must equal data.crop ({c.data.crop}) when data.flow_mode is 'crop'")
    if c.model.dtype not in DTYPES:
        raise ConfigError(f"model.dtype must be one of {DTYPES}; got {c.model.dtype!r}")
    for key in ("model.width", "model.input_size", "train.steps", "train.batch_size", "train.checkpoint_every", "train.log_every", "train.eval_every", "eval.batch_size"):
        section, leaf = key.split(".")
        if c[section][leaf] <= 0:
            raise ConfigError(f"{key} must be positive; got {c[section][leaf]}")
    if c.model.input_size < 32:
        raise ConfigError(f"model.input_size must be at least 32 (five stride-2 stages); got {c.model.input_size}")
    if c.train.batch_size < 2:
        raise ConfigError("train.batch_size must be at least 2 (the ranking loss compares samples)")
    if c.train.learning_rate <= 0:
        raise ConfigError(f"train.learning_rate must be positive; got {c.train.learning_rate}")
    # The ranking loss divides by the temperature; negative weights or noise make no sense.
    for key, low, strict in (
        ("loss.temperature", 0.0, True), ("loss.weight", 0.0, False), ("loss.augment_sigma", 0.0, False),
        ("train.weight_decay", 0.0, False), ("train.grad_clip", 0.0, False), ("train.warmup_steps", 0, False),
        ("train.keep_checkpoints", 1, False), ("train.val_pairs", 1, False), ("train.pca_fit_pairs", 2, False),
        ("data.crop", 1, False), ("data.flow_margin", 0, False), ("data.equalize", 0.0, False), ("data.crop_below", 0, False), ("data.flow_scale", 1, False), ("data.prepare_workers", 1, False), ("data.loader_workers", 0, False),
    ):
        section, leaf = key.split(".")
        v = c[section][leaf]
        if v < low or (strict and v == low):
            raise ConfigError(f"{key} must be {'>' if strict else '≥'} {low}; got {v}")
    heads = tuple(c.loss.head_weights)
    if heads and (len(heads) != len(DOF_NAMES) or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 for v in heads)):
        raise ConfigError(f"loss.head_weights must be empty or six numbers ≥ 0 (x, y, z, roll, pitch, yaw), e.g. "
                          f"--set 'loss.head_weights=(2, 2, 0.5, 2, 2, 2)'; got {heads}")
    try:
        flow_window(c)
    except ValueError as e:
        raise ConfigError(f"data.flow_mode / data.crop / data.crop_below / data.equalize / data.flow_scale / model.input_size: {e}") from None
    if not 0.0 <= c.model.bn_momentum < 1.0:
        raise ConfigError(f"model.bn_momentum must be in [0, 1); got {c.model.bn_momentum}")
    if not c.model.stage_sizes or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0 for v in c.model.stage_sizes):
        raise ConfigError(f"model.stage_sizes must be a sequence of positive block counts like (2, 2, 2, 2); got {tuple(c.model.stage_sizes)}")
    if not c.model.decoder or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0 for v in c.model.decoder):
        raise ConfigError(f"model.decoder must be a sequence of positive layer widths like (64, 32); got {tuple(c.model.decoder)}")
    if c.data.synthetic.enabled:
        try:
            parse_size(c.data.synthetic.size)
        except ValueError as e:
            raise ConfigError(f"data.synthetic.size: {e}") from None
        if c.data.synthetic.frames < 2:
            raise ConfigError(f"data.synthetic.frames must be at least 2; got {c.data.synthetic.frames}")
        if c.data.synthetic.drives not in ("random", "kitti"):
            raise ConfigError(f"data.synthetic.drives must be 'random' or 'kitti'; got {c.data.synthetic.drives!r}")
        try:  # before any rendering: a misspelt family fails now
            synthetic_worlds(c)
        except ValueError as e:
            raise ConfigError(f"data.synthetic.worlds: {e}") from None
    else:
        if not c.data.root:
            raise ConfigError("data.root is empty: set it to a KITTI odometry root (see bin/prepare_kitti.sh)")
        if not Path(c.data.root).expanduser().is_dir():
            raise ConfigError(f"data.root {c.data.root!r}: folder not found (expected ROOT/sequences and ROOT/poses)")


def check_devices(config: ml_collections.ConfigDict, *, device_count: int) -> None:
    """Refuse batches that the ``device_count`` devices do not divide (where training starts)."""
    for key in ("train.batch_size", "eval.batch_size"):
        section, leaf = key.split(".")
        if config[section][leaf] % device_count:
            raise ConfigError(f"{key} = {config[section][leaf]} is not divisible by the {device_count} devices")


def flow_window(config: ml_collections.ConfigDict) -> FlowWindow:
    """The flow window a config trains on (``data.flow_mode``, ``data.crop``, ``model.input_size``,
    ``data.flow_margin``, ``data.crop_below``, ``data.equalize``, ``data.flow_scale``); the run's
    ``config.json`` records it, so prediction computes and cuts the same flow."""
    d = config.data
    return FlowWindow(d.flow_mode, d.crop, config.model.input_size, d.flow_margin, d.crop_below, float(d.equalize), d.flow_scale)


def loss_weights(config: ml_collections.ConfigDict) -> float | tuple[float, ...]:
    """λ of the L1 term: ``loss.weight`` for every head, or ``loss.head_weights``' six values
    (x, y, z, roll, pitch, yaw) where given."""
    heads = tuple(float(v) for v in config.loss.head_weights)
    return heads or float(config.loss.weight)


def synthetic_worlds(config: ml_collections.ConfigDict) -> dict[str, str]:
    """``data.synthetic.worlds`` as sequence name → world family, checked against the catalogue."""
    c = config.data
    names = tuple(dict.fromkeys([*c.train_sequences, *c.val_sequences, *c.test_sequences]))
    return parse_worlds(tuple(c.synthetic.worlds), names)


def user_cache() -> Path:
    """The user's cache folder for vocal-jax (``$XDG_CACHE_HOME/vocal-jax``, default ``~/.cache/vocal-jax``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vocal-jax"


def resolve_paths(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Fill empty ``data.root`` / ``data.cache`` for synthetic data with the user cache folder."""
    base = user_cache()
    with config.unlocked():
        if config.data.synthetic.enabled and not config.data.root:
            config.data.root = str(base / config.data.synthetic.name / "data")
        if not config.data.cache:
            root = Path(config.data.root).expanduser()
            config.data.cache = str(base / config.data.synthetic.name / "flow") if config.data.synthetic.enabled else str(root / "flow_cache")
    return config


def to_json(config: ml_collections.ConfigDict) -> str:
    """The resolved config as stable JSON (tuples become lists)."""
    return json.dumps(json.loads(config.to_json()), indent=2, sort_keys=True)


def read_run_config(path: str | os.PathLike) -> ml_collections.ConfigDict:
    """A run's recorded config (``RUN/config.json``), refused if it lacks a key of today's.

    Raises:
      ConfigError: naming the keys a run trained by an older vocal-jax does not record, with
        the values today's defaults give them (a key is added with the default that keeps the
        old behaviour, so those are the values the run was trained with).
    """
    recorded = json.loads(Path(path).read_text())
    defaults = json.loads(to_json(base_config()))

    def missing(default: dict, run: dict, prefix: str) -> list[str]:
        out = []
        for key, value in default.items():
            if key not in run:
                out.append(f"{prefix}{key} (default {json.dumps(value)})")
            elif isinstance(value, dict) and isinstance(run[key], dict):
                out.extend(missing(value, run[key], f"{prefix}{key}."))
        return out

    absent = missing(defaults, recorded, "")
    if absent:
        raise ConfigError(
            f"{path}: this run was trained by an older vocal-jax and does not record {', '.join(absent[:6])}; "
            "train it again, or add those keys with those values to its config.json"
        )
    return ml_collections.ConfigDict(recorded)


def parse_size(text: str) -> tuple[int, int]:
    """``"1241x376"`` → (1241, 376)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must look like WIDTHxHEIGHT, e.g. 1241x376; got {text!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"size must be positive; got {text!r}")
    return w, h
