"""Checkpoints (vocal_jax.checkpoints): keep the last N and the best, choose a step, restore
state, loader position and the typed meta record."""

from __future__ import annotations

import sys
import time
import types

import jax.numpy as jnp
import numpy as np
import pytest

from vocal_jax import checkpoints
from vocal_jax.checkpoints import CheckpointError, Meta
from vocal_jax.flow import Camera


def _meta(step: int) -> Meta:
    rng = np.random.default_rng(step)
    return Meta(step=step, label_mean=np.zeros(6), label_std=np.ones(6), ranking_mean=rng.normal(size=(6, 4)),
                ranking_direction=rng.normal(size=(6, 4)), ranking_pairs=12, camera=Camera(60.0, 60.0, 47.5, 15.5, 96, 32))


def _tree(step: int) -> dict:
    return {"w": jnp.full((2, 3), float(step), jnp.float32), "n": jnp.asarray(step, jnp.int32)}


def test_checkpoints_choose_and_restore(tmp_path):
    manager = checkpoints.make_manager(tmp_path, keep=2)
    with pytest.raises(CheckpointError, match="no checkpoints"):
        checkpoints.choose_step(manager, "best")
    for step, val_loss in ((2, 0.5), (4, 0.2), (6, None), (8, 0.9)):
        checkpoints.save(manager, step, _tree(step), loader={"position": step}, meta=_meta(step),
                     metrics=None if val_loss is None else {checkpoints.BEST_METRIC: val_loss})
    manager.wait_until_finished()
    # The last 2 and the best by validation loss are kept.
    assert sorted(manager.all_steps()) == [4, 6, 8]
    assert checkpoints.choose_step(manager, "best") == 4
    assert checkpoints.choose_step(manager, "latest") == 8
    assert checkpoints.choose_step(manager, "6") == checkpoints.choose_step(manager, 6) == 6
    with pytest.raises(CheckpointError, match=r"no checkpoint of step 2 \(have \[4, 6, 8\]\)"):
        checkpoints.choose_step(manager, 2)
    state, loader, meta = checkpoints.restore(manager, 6, checkpoints.abstract_like(_tree(0)))
    np.testing.assert_array_equal(state["w"], np.full((2, 3), 6.0))
    assert int(state["n"]) == 6 and state["w"].dtype == jnp.float32
    assert loader == {"position": 6} and meta.step == 6
    np.testing.assert_array_equal(meta.ranking_direction, _meta(6).ranking_direction)
    assert meta.frame_size == (96, 32) and meta.camera == Camera(60.0, 60.0, 47.5, 15.5, 96, 32) and meta.ranking_pairs == 12 and meta.label_std.tolist() == [1.0] * 6
    manager.close()
    # Evaluation's read-only view of the same folder.
    reader = checkpoints.make_manager(tmp_path, keep=1, read_only=True)
    assert checkpoints.choose_step(reader, "best") == 4 and sorted(reader.all_steps()) == [4, 6, 8]
    reader.close()


def test_best_without_any_validation_is_the_latest(tmp_path):
    manager = checkpoints.make_manager(tmp_path, keep=3)
    for step in (3, 6):
        checkpoints.save(manager, step, _tree(step), loader={}, meta=_meta(step))
    manager.wait_until_finished()
    assert checkpoints.choose_step(manager, "best") == 6
    manager.close()


def test_a_failed_restore_leaves_no_tracebacks_behind(tmp_path):
    """Fault: `eval --step N` of a damaged checkpoint printed its one-line error among hundreds of
    "RuntimeError: Event loop is closed" tracebacks (tensorstore finishing the failed restore's
    other reads after orbax had closed its event loop). Now those are dropped, and any other
    unraisable exception still reaches the hook that was there before."""
    seen: list[BaseException] = []
    previous = sys.unraisablehook
    sys.unraisablehook = lambda u: seen.append(u.exc_value)
    try:
        tree = {f"a{i}": jnp.full((128, 128), float(i)) for i in range(300)}  # many reads in flight
        manager = checkpoints.make_manager(tmp_path, keep=1)
        checkpoints.save(manager, 1, tree, loader={}, meta=_meta(1))
        checkpoints.finish(manager)
        for f in (tmp_path / "checkpoints" / "1" / "state" / "d").iterdir():
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
        reader = checkpoints.make_manager(tmp_path, keep=1, read_only=True)
        with pytest.raises(CheckpointError, match="checkpoint step 1 cannot be restored"):
            checkpoints.restore(reader, 1, checkpoints.abstract_like(tree))
        time.sleep(1.0)  # the leftover reads complete on tensorstore's threads after the error
        assert not [e for e in seen if "Event loop is closed" in str(e)]
        other = ValueError("something else")
        sys.unraisablehook(types.SimpleNamespace(exc_type=ValueError, exc_value=other, exc_traceback=None, err_msg=None, object=None))
        assert seen == [other]
        reader.close()
    finally:
        # As in any process after a failed restore: late callbacks stay dropped (pytest's own
        # hook would report them as warnings of whichever test runs next).
        checkpoints._drop_closed_loop_callbacks(previous)


def test_a_restore_that_works_gives_the_hook_back(tmp_path):
    """The callbacks are held from the start of every restore (they arrive before a failure
    reaches `restore`); one that works puts back the hook it found, and hides nothing."""
    hook = sys.unraisablehook
    manager = checkpoints.make_manager(tmp_path, keep=1)
    checkpoints.save(manager, 1, _tree(1), loader={}, meta=_meta(1))
    checkpoints.finish(manager)
    reader = checkpoints.make_manager(tmp_path, keep=1, read_only=True)
    state, _, meta = checkpoints.restore(reader, 1, checkpoints.abstract_like(_tree(1)))
    assert meta.step == 1 and sys.unraisablehook is hook
    reader.close()
