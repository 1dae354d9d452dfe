"""The docstring examples of every vocal_jax module run, and hold (``doctest``)."""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "vocal_jax"
MODULES = sorted(
    ".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__") for p in PACKAGE.rglob("*.py")
)
OPTIONS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str) -> None:
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=OPTIONS, report=False, verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} docstring examples failed (python -m doctest -v {module.__file__})"


def test_there_are_examples_to_run() -> None:
    attempted = {}
    for name in MODULES:
        finder = doctest.DocTestFinder()
        attempted[name] = sum(len(t.examples) for t in finder.find(importlib.import_module(name)))
    assert sum(attempted.values()) >= 10, attempted
    assert attempted["vocal_jax.rnc_loss"] > 0 and attempted["vocal_jax.metrics"] > 0
