"""vocal_jax.process: the command started again with huge pages, at most once, and only where
glibc and the kernel would give them."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from vocal_jax import process

MADVISE = "always [madvise] never"


def test_the_tunable_is_added_once_and_a_users_choice_is_kept():
    env = process.huge_pages_environment({"PATH": "/bin"}, glibc="glibc 2.36", thp=MADVISE)
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    assert process.huge_pages_environment(env, glibc="glibc 2.36", thp=MADVISE) is None  # the new process does not start again
    joined = process.huge_pages_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, glibc="glibc 2.40", thp=MADVISE)
    assert joined["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert process.huge_pages_environment({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, glibc="glibc 2.36", thp=MADVISE) is None


@pytest.mark.parametrize(
    "glibc, thp",
    [("glibc 2.34", MADVISE), ("", MADVISE), ("musl 1.2", MADVISE), ("glibc 2.36", "[always] madvise never"), ("glibc 2.36", "always madvise [never]"), ("glibc 2.36", "")],
)
def test_nothing_changes_where_huge_pages_would_not_come(glibc, thp):
    assert process.huge_pages_environment({}, glibc=glibc, thp=thp) is None


def test_the_process_starts_again_with_the_tunable_and_its_arguments():
    try:
        offered = process.huge_pages_environment({}, glibc=os.confstr("CS_GNU_LIBC_VERSION") or "", thp=process.THP_SETTING.read_text())
    except (OSError, ValueError):
        offered = None
    if offered is None:
        pytest.skip("this machine gives no huge pages on request (or its C library cannot ask): nothing to start again")
    script = textwrap.dedent(
        """
        import os, sys
        from vocal_jax import process
        print(os.getpid(), os.environ.get("GLIBC_TUNABLES"), sys.argv[1:], flush=True)
        process.exec_with_huge_pages()
        print("done", flush=True)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", script, "a", "b c"], env=env, capture_output=True, text=True, timeout=60, check=True).stdout.splitlines()
    first, second, done = out
    assert first.split(" ", 1)[1] == "None ['a', 'b c']"
    assert second == f"{first.split()[0]} glibc.malloc.hugetlb=1 ['a', 'b c']"  # the same process, its arguments kept
    assert done == "done"
