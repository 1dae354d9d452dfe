"""Files written whole or not at all: a temporary name in the same folder, then a rename.

Every file the project writes goes through here, so a run killed at any moment (even by
SIGKILL) never leaves a truncated PNG, pose file, array or report that reads as valid: a
reader sees the old file or the new one. The temporary name starts with a dot and carries the
writer's pid, so two processes never share one and a crash leaves only a hidden ``.NAME.tmpPID``.

>>> import tempfile, pathlib
>>> with tempfile.TemporaryDirectory() as d:
...     path = write_text(pathlib.Path(d) / "a" / "note.txt", "hello\\n")
...     path.read_text(), sorted(p.name for p in path.parent.iterdir())
('hello\\n', ['note.txt'])
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def temporary(path: str | os.PathLike, suffix: str = "") -> Path:
    """The temporary name :func:`replacing` writes ``path`` under (``suffix``: an extension a
    writer insists on, e.g. ``.npy`` for :func:`numpy.save` or ``.png`` for matplotlib)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid()}{suffix}")


@contextlib.contextmanager
def replacing(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``, on failure it is removed.

    The parent folder is created first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    return write_bytes(path, text.encode("utf-8"))


def save_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    """:func:`numpy.save` ``array`` to ``path`` atomically; returns ``path``."""
    with replacing(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)
    return Path(path)
