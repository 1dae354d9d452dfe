"""Shared fixtures: a tiny KITTI-layout dataset of translated noise textures, the tiny training
config, one trained run shared by the session, and the one-line error check."""

from __future__ import annotations

import dataclasses
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

# One persistent XLA compilation cache for this test session and the processes it starts
# (set before JAX is imported): the kill-and-resume and multi-process tests compile the same
# step several times, which otherwise dominates the suite's run time.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="vocal-jax-xla-"))

import cv2
import numpy as np
import pytest

from vocal_jax import geometry
from vocal_jax.data import kitti

TOY_K = np.array([[200.0, 0, 120.0], [0, 200.0, 60.0], [0, 0, 1.0]])


def smooth_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Multi-scale noise, so Farneback has structure at every scale."""
    out = np.zeros((height, width), np.float32)
    for scale in (2, 4, 8, 16):
        small = rng.normal(size=(height // scale + 2, width // scale + 2)).astype(np.float32)
        out += cv2.resize(small, (width + 2 * scale, height + 2 * scale), interpolation=cv2.INTER_CUBIC)[scale : scale + height, scale : scale + width] * scale**0.5
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


def make_toy_sequence(root: Path, name: str = "00", *, frames: int = 6, width: int = 240, height: int = 120, seed: int = 0) -> Path:
    """Frames of a texture translated by a known sub-pixel shift per frame; poses move forward.

    The images are not physically tied to the poses (the renderer's tests do that); they give
    the cache and pipeline real PNGs, real flow and real labels to carry.
    """
    rng = np.random.default_rng(seed)
    big = smooth_texture(rng, height + 64, width + 64)
    seq = root / "sequences" / name
    for i in range(frames):
        shift = np.array([[1, 0, -32 + 1.5 * i], [0, 1, -32 - 0.5 * i]], np.float32)
        img = cv2.warpAffine(big, shift, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        kitti.write_image(seq / "image_0" / f"{i:06d}.png", img)
    rel = np.zeros((frames - 1, 6))
    rel[:, 2] = rng.uniform(0.2, 1.4, frames - 1)
    rel[:, 4] = rng.normal(scale=0.03, size=frames - 1)
    kitti.write_poses(root / "poses" / f"{name}.txt", geometry.chain(geometry.se3_from_6dof(rel)))
    kitti.write_calib(seq / "calib.txt", TOY_K)
    kitti.write_times(seq / "times.txt", frames)
    return seq


@pytest.fixture
def toy_root(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    for k, name in enumerate(("00", "01")):
        make_toy_sequence(root, name, frames=9 + 4 * k, seed=k)
    return root


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory) -> Path:
    """Three toy sequences of 24 frames (00, 01 train; 02 validation and test), per test module."""
    root = tmp_path_factory.mktemp("toy") / "data"
    for k, name in enumerate(("00", "01", "02")):
        make_toy_sequence(root, name, frames=24, seed=k)
    return root


SLOW_CHUNKS = """
import time
import vocal_jax.data.cache as c
real = c._compute_chunk
def slow(*a):
    time.sleep(60)
    return real(*a)
c._compute_chunk = slow
"""
"""A ``sitecustomize.py`` whose flow chunks take a minute, in the workers too (spawned: they
import sitecustomize): a command held in its flow stage, for the stop-and-kill tests."""


TINY_SETS = (
    "data.synthetic.enabled=False", "data.train_sequences=00,01", "data.val_sequences=02", "data.test_sequences=02",
    "data.crop=96", "model.width=4", "model.stage_sizes=(1, 1)", "model.decoder=(8, 4)", "train.log_every=1",
)
"""The ``--set`` overrides of :func:`tiny_config` on ``synthetic:runlocal``, for CLI tests."""


def tiny_config(root: Path, cache: Path, *extra: str):
    """The tiny training config of the loop tests: width 4, two one-block stages (a ResNet-18
    step compiles ~3× longer), 96 px crop resized to 32, batch 8.

    Tests that train with it and ``train.steps=12`` share one compiled step (and predict
    program) through the persistent compilation cache set above.
    """
    from vocal_jax import config as config_lib

    cfg = config_lib.load_config("synthetic:runlocal")
    config_lib.apply_overrides(cfg, [f"data.root={root}", f"data.cache={cache}", *TINY_SETS, *extra])
    return cfg


def logged_losses(run: Path) -> dict[int, list]:
    """Per logged training step of ``run/metrics.jsonl``: [loss, loss/x, …, loss/yaw]."""
    import json

    out = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if "loss/x" in r:
            out[r["step"]] = [r["loss"]] + [r[f"loss/{n}"] for n in ("x", "y", "z", "roll", "pitch", "yaw")]
    return out


def one_line_error(capsys: pytest.CaptureFixture[str], *fragments: str) -> str:
    """The command's stderr: exactly one ``vocal-jax: error:`` line holding every fragment."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("vocal-jax: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


# ---------------------------------------------------------------------------------------------
# One trained run for the whole session.

RUN_SETS = ("train.steps=12", "train.checkpoint_every=4", "train.eval_every=100")
"""The 12-step schedule of the tiny runs (tests/test_loop.py's too: one compiled step for all)."""


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A tiny run trained once per session, for the tests that need *a* trained run.

    Attributes:
      root: rendered KITTI-layout data: 00 and 01 (street, 24 frames each) train; 02 (parking,
        120 frames, about 124 m: long enough for KITTI's 100 m drift segments) validates and tests.
      cache: its flow cache (every sequence computed).
      run: the run folder (:data:`TINY_SETS` and :data:`RUN_SETS`: checkpoints 8 and 12 kept; no
        validation, so the best step is the latest; a window 12 rows taller than the square).
      sets: the ``--set`` overrides it was trained with, paths included.
    """

    root: Path
    cache: Path
    run: Path
    sets: tuple[str, ...]


def tree_state(folder: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``folder`` with its size and modification time (ns)."""
    return {str(p.relative_to(folder)): (p.lstat().st_size, p.lstat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="session")
def session_trained_run(tmp_path_factory: pytest.TempPathFactory) -> TrainedRun:
    """The session's :class:`TrainedRun`, trained on first use. Read it, never write into it:
    tests take :func:`trained_run`, which checks that; a module fixture that needs to change
    the run copies it."""
    from vocal_jax import config as config_lib
    from vocal_jax.loop import train_and_evaluate
    from vocal_jax.synth import dataset

    base = tmp_path_factory.mktemp("trained")
    root, cache = base / "data", base / "cache"
    dataset.synthesize(root, ["00", "01"], frames=24, seed=5, size=(320, 120), progress=False)
    dataset.synthesize(root, ["02"], frames=120, seed=5, size=(320, 120), progress=False, worlds="parking")
    # Its window reaches 12 rows below the centre square (a 32 × 36 input), so that eval and
    # predict run the (rows, columns) window end to end; tests/test_loop.py's runs are square.
    sets = (f"data.root={root}", f"data.cache={cache}", *TINY_SETS, *RUN_SETS, "data.crop_below=12")
    cfg = config_lib.load_config("synthetic:runlocal")
    config_lib.apply_overrides(cfg, list(sets))
    train_and_evaluate(cfg, base / "run", progress=False)
    # eval keeps each sequence's classical baseline in the flow cache (vocal_jax.baselines):
    # kept once here, so that the tests' evals only read the shared cache.
    from vocal_jax.evaluate import evaluate_run

    evaluate_run(base / "run", out=base / "first-eval", progress=False)
    return TrainedRun(root=root, cache=cache, run=base / "run", sets=sets)


@pytest.fixture
def trained_run(session_trained_run: TrainedRun) -> Iterator[TrainedRun]:
    """:func:`session_trained_run`, checked unchanged after the test (its data, cache and run
    folder: tests write their outputs elsewhere, so none depends on another's writes)."""
    base = session_trained_run.run.parent
    before = tree_state(base)
    yield session_trained_run
    after = tree_state(base)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"the test wrote into the shared trained run: {changed[:10]}"
