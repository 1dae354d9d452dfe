"""Progress bars that suit where the output goes.

On a terminal (or in a notebook) a live tqdm bar. Written to a file or a pipe (CI logs,
``nohup``, ``| tee``), a live bar would leave one carriage-return update per step in the log;
there the same bar prints one ordinary line every :data:`LOG_INTERVAL_S` seconds instead, and
a last line when it closes.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import IO, Any

from tqdm import tqdm as _plain_tqdm
from tqdm.auto import tqdm as _live_tqdm

LOG_INTERVAL_S = 10.0


LINE_FORMAT = "{desc}: {n_fmt}/{total_fmt} ({percentage:.0f}%) [{elapsed}<{remaining}, {rate_fmt}]{postfix}"
LINE_FORMAT_OPEN = "{desc}: {n_fmt} [{elapsed}, {rate_fmt}]{postfix}"  # no known total


class _Lines:
    """A stream that passes whole lines and drops tqdm's bare "\n" and "\r" between them."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        if text.strip():
            self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()


class _LineBar(_plain_tqdm):
    """tqdm writing whole lines, at most every ``mininterval`` seconds."""

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        text = (self.__str__() if msg is None else msg).strip()
        if text:
            self.fp.write(text + "\n")
            self.fp.flush()
        return True


def _interactive(stream: IO[str]) -> bool:
    return bool(getattr(stream, "isatty", lambda: False)()) or "ipykernel" in sys.modules


def bar(
    iterable: Iterable[Any] | None = None,
    *,
    total: float | None = None,
    desc: str,
    unit: str,
    enabled: bool = True,
    initial: float = 0,
    file: IO[str] | None = None,
) -> _plain_tqdm:
    """A progress bar over ``iterable`` (or updated by hand up to ``total``).

    Args:
      iterable: what to iterate, or None to call ``update`` yourself.
      total: the expected count (default: ``len(iterable)`` where it has one).
      desc: the label, e.g. "train".
      unit: the unit of one update, e.g. "step".
      enabled: False gives a silent bar (same interface).
      initial: the count already done (a resumed run).
      file: where to write (default standard error).

    Returns:
      A ``tqdm`` instance.
    """
    stream = file if file is not None else sys.stderr
    if _interactive(stream):
        return _live_tqdm(iterable, total=total, desc=desc, unit=unit, disable=not enabled, initial=initial, file=stream, dynamic_ncols=True)
    return _LineBar(
        iterable, total=total, desc=desc, unit=unit, disable=not enabled, initial=initial, file=_Lines(stream),
        mininterval=LOG_INTERVAL_S, bar_format=LINE_FORMAT if total is not None or hasattr(iterable, "__len__") else LINE_FORMAT_OPEN,
    )
