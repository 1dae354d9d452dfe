"""Progress bars (vocal_jax.progress): whole lines, now and then, where the output is a log."""

from __future__ import annotations

import io

from vocal_jax import progress


def test_a_log_gets_few_whole_lines():
    buf = io.StringIO()  # not a terminal
    bar = progress.bar(total=1000, desc="train", unit="step", file=buf)
    for _ in range(1000):
        bar.update(1)
    bar.close()
    text = buf.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert 1 <= len(lines) <= 3, lines  # the first and the last, not one per update
    assert "train" in lines[-1] and "1000/1000" in lines[-1]


def test_an_iterable_with_an_initial_count():
    buf = io.StringIO()
    assert list(progress.bar(range(50), desc="eval", unit="seq", file=buf, initial=0)) == list(range(50))
    assert buf.getvalue().splitlines()[-1].count("50/50") == 1
    buf = io.StringIO()
    bar = progress.bar(total=10, initial=4, desc="train", unit="step", file=buf)  # a resumed run
    bar.update(6)
    bar.close()
    assert "10/10" in buf.getvalue().splitlines()[-1]


def test_disabled_writes_nothing():
    buf = io.StringIO()
    bar = progress.bar(total=100, desc="train", unit="step", enabled=False, file=buf)
    for _ in range(100):
        bar.update(1)
    bar.set_postfix_str("loss=1", refresh=False)
    bar.close()
    assert buf.getvalue() == ""


def test_a_terminal_gets_the_live_bar():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    bar = progress.bar(total=3, desc="train", unit="step", file=Tty())
    assert not isinstance(bar, progress._LineBar)
    bar.close()
    log = progress.bar(total=3, desc="train", unit="step", file=io.StringIO())
    assert isinstance(log, progress._LineBar)
    log.close()
