"""The command's process: how it starts (the host's allocator, the compilation cache, quiet
libraries) and how it stops (SIGINT and SIGTERM).

Everything here acts on the whole process, so only the ``vocal-jax`` command and the
benchmarks that stand in for it call it; the library itself never does.

**Huge pages for the host's buffers.** XLA:CPU allocates every buffer of a program anew at each
call (the paper's stem output alone, 64 × 112² × 384 floats, is 1.2 GB), glibc hands blocks that
large to ``mmap``, and the kernel then faults them in 4 KiB at a time, each call again. Where
transparent huge pages are offered on request (``/sys/kernel/mm/transparent_hugepage/enabled``
is ``madvise``, the common default), glibc's tunable ``glibc.malloc.hugetlb=1`` asks for them,
so a large buffer costs hundreds of faults instead of hundreds of thousands. On a 2-core Zen 5
AMD EPYC a ReLU over a 308 MB array took 23 ms with it against 97 without, the default's training
step 133–155 ms against 196–216; on a Zen 3, whose convolutions are slower, the README's main
job took 450–484 s against 553–589 (benchmarks/RESULTS.md, "Huge pages"). glibc reads its tunables only when
a process starts, so :func:`exec_with_huge_pages` starts the command again, at once, with the
tunable set (before any work: nothing is done twice). A ``GLIBC_TUNABLES`` that already names
``glibc.malloc.hugetlb`` is the user's choice and is kept (``glibc.malloc.hugetlb=0`` turns it
off). On accelerators the devices' memory is not glibc's; the host's buffers gain the same.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import warnings
from collections.abc import Mapping
from pathlib import Path

EXIT_INTERRUPTED = 130  # the shell's 128 + SIGINT
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
THP_SETTING = Path("/sys/kernel/mm/transparent_hugepage/enabled")
GLIBC_WITH_HUGETLB = (2, 35)  # the first glibc with the tunable


def huge_pages_environment(environ: Mapping[str, str], *, glibc: str, thp: str) -> dict[str, str] | None:
    """The environment to start again with, or None where nothing would change.

    Args:
      environ: the process's environment.
      glibc: ``os.confstr("CS_GNU_LIBC_VERSION")``, e.g. ``"glibc 2.36"`` ("" where not glibc).
      thp: the text of :data:`THP_SETTING`, e.g. ``"always [madvise] never"`` ("" where absent).

    Returns:
      ``environ`` with :data:`HUGE_PAGES_TUNABLE` added to ``GLIBC_TUNABLES``, where glibc knows
      the tunable, the kernel gives huge pages on request only (with ``[always]`` every block
      gets them anyway) and the user has not set the tunable; else None.

    >>> env = huge_pages_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, glibc="glibc 2.36", thp="always [madvise] never")
    >>> env["GLIBC_TUNABLES"]
    'glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1'
    >>> huge_pages_environment({}, glibc="glibc 2.31", thp="always [madvise] never") is None
    True
    """
    name, _, version = glibc.partition(" ")
    try:
        known = name == "glibc" and tuple(int(v) for v in version.split(".")[:2]) >= GLIBC_WITH_HUGETLB
    except ValueError:
        known = False
    tunables = environ.get("GLIBC_TUNABLES", "")
    if not known or "[madvise]" not in thp or "glibc.malloc.hugetlb" in tunables:
        return None
    return {**environ, "GLIBC_TUNABLES": f"{tunables}:{HUGE_PAGES_TUNABLE}" if tunables else HUGE_PAGES_TUNABLE}


def exec_with_huge_pages() -> None:
    """Start this process again, with the same arguments, under :data:`HUGE_PAGES_TUNABLE`.

    Returns without doing anything where :func:`huge_pages_environment` says nothing would
    change (another OS or C library, huge pages never or always given, the tunable already
    set: in the new process, so it starts again at most once).
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        glibc = os.confstr("CS_GNU_LIBC_VERSION") or ""
        thp = THP_SETTING.read_text()
    except (OSError, ValueError):
        return
    env = huge_pages_environment(os.environ, glibc=glibc, thp=thp)
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    # orig_argv keeps the interpreter's own options and how the command was named (a script,
    # ``-m vocal_jax.cli``); the interpreter is this one.
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def enable_compilation_cache() -> None:
    """Keep compiled programs on disk, so a resumed or repeated run does not compile again.

    ``JAX_COMPILATION_CACHE_DIR`` (JAX's own setting) wins; the default is the user cache.
    """
    import jax

    from vocal_jax.config import user_cache

    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(user_cache() / "xla"))


def quiet_libraries() -> None:
    """Hide the libraries' informational chatter (orbax's read-only notes, absl warnings)."""
    import absl.logging

    # Above ERROR: orbax logs a traceback per thread for a failed save, which the one-line
    # error already reports (with --verbose they are shown).
    absl.logging.set_verbosity(absl.logging.FATAL)
    for name in ("absl", "orbax", "jax", "grain"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    warnings.filterwarnings("ignore", module=r"orbax\..*")


class Interrupts:
    """SIGINT and SIGTERM for one command: the first unwinds (KeyboardInterrupt), so the
    ``finally`` blocks run; a second, while they run (a checkpoint being finished, workers
    stopped), ends the process at once with one line instead of a traceback in the middle of
    that clean-up."""

    def __init__(self) -> None:
        self.received = False

    def __call__(self, signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        if self.received:
            print(f"vocal-jax: {name} again; stopped at once", file=sys.stderr, flush=True)
            os._exit(EXIT_INTERRUPTED)
        self.received = True
        raise KeyboardInterrupt(name)
