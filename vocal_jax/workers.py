"""Worker processes: the one pool behind the flow cache, the synthetic renders and footage.

A :class:`WorkerPool` of ``n`` processes runs zero-argument calls (``functools.partial`` of
module-level functions) and hands back their results, either as each finishes
(:meth:`WorkerPool.unordered`) or in submission order with a bounded number in flight
(:meth:`WorkerPool.ordered`, for streams whose memory must not grow), or started at once and
collected later (:meth:`WorkerPool.started`). With ``n ≤ 1`` the calls run in this process, so
a 1-core machine pays no hand-off.

Every worker runs OpenCV on one thread (one process per core; OpenCV's own pool would
oversubscribe them), ignores Ctrl-C (the parent stops the pool, so there is no traceback per
worker), and exits when its parent dies, even by kill -9, instead of computing on as an
orphan. Any failure, Ctrl-C or SIGTERM in the parent, or a consumer that stops reading, ends
every worker at once; whatever the calls write must therefore be atomic.

The pool imports nothing of the package and no JAX: workers are spawned (not forked, since
the parent may hold JAX's threads, which fork would corrupt), and each imports only what its
calls need.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import cv2

PARENT_POLL_S = 0.5
"""How often a worker checks that its parent is alive (seconds)."""

Call = Callable[[], Any]


def one_thread() -> None:
    """Run OpenCV on one thread in this process."""
    cv2.setNumThreads(1)


def init_worker(parent: int) -> None:
    """Worker set-up: one OpenCV thread, Ctrl-C left to the parent, exit with the parent."""
    one_thread()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


@contextlib.contextmanager
def _in_process() -> Iterator[None]:
    threads = cv2.getNumThreads()
    one_thread()
    try:
        yield
    finally:
        cv2.setNumThreads(threads)


class WorkerPool:
    """Up to ``workers`` spawned processes, started on first use and shared by every call.

    Use as a context manager: leaving it normally waits for the workers to finish; leaving it
    by an exception (Ctrl-C included) terminates them.

    >>> from functools import partial
    >>> with WorkerPool(1) as pool:
    ...     sorted(pool.unordered([partial(pow, 2, k) for k in range(4)]))
    [1, 2, 4, 8]
    """

    def __init__(self, workers: int) -> None:
        self.workers = max(1, int(workers))
        self._pool: cf.ProcessPoolExecutor | None = None

    def _executor(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            ctx = multiprocessing.get_context("spawn")
            self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=init_worker, initargs=(os.getpid(),))
        return self._pool

    def unordered(self, calls: Iterable[Call]) -> Iterator[Any]:
        """Run every call; yield the results as each finishes."""
        calls = list(calls)
        if self.workers <= 1 or len(calls) <= 1:
            with _in_process():
                for call in calls:
                    yield call()
            return
        futures = [self._executor().submit(call) for call in calls]
        try:
            for fut in cf.as_completed(futures):
                yield fut.result()
        except BaseException:
            self.stop()
            raise

    def ordered(self, calls: Iterable[Call], *, in_flight: int) -> Iterator[Any]:
        """Run calls drawn lazily from ``calls``; yield results in order, at most ``in_flight`` pending."""
        if self.workers <= 1:
            with _in_process():
                for call in calls:
                    yield call()
            return
        pending: collections.deque[cf.Future] = collections.deque()
        try:
            for call in calls:
                pending.append(self._executor().submit(call))
                if len(pending) >= max(1, in_flight):
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        except BaseException:
            self.stop()
            raise

    def started(self, calls: Iterable[Call]) -> Iterator[Any]:
        """Start every call now; the returned iterator yields their results in submission order.

        The workers compute while this process goes on with other work (e.g. ``eval``'s
        classical baseline beside the model's predictions). With ``workers ≤ 1`` each call runs
        here, when its result is asked for.
        """
        calls = list(calls)
        if self.workers <= 1:
            return self.ordered(calls, in_flight=1)
        futures = [self._executor().submit(call) for call in calls]
        return self._in_order(futures)

    def _in_order(self, futures: list[cf.Future]) -> Iterator[Any]:
        try:
            for fut in futures:
                yield fut.result()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """End the workers now: queued calls are dropped, running ones terminated."""
        if self._pool is None:
            return
        processes = list((getattr(self._pool, "_processes", None) or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
        for proc in processes:
            proc.join(timeout=5)
        self._pool = None

    def close(self) -> None:
        """Wait for the workers to finish and release them."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.stop()
