"""The batch smoother's independent solves, spread over worker processes.

The settling passes of :mod:`fmograph.smoother.batch` try many solves that do not depend on
each other: a hit's window with and without it and from either side carried across, a
junction's candidate intervals, a head's starts, a bounce shifted either way.  Each is a few
tens of milliseconds of small-matrix numpy, bound by the interpreter (threads would share one
core), so they go to forked processes.

Results do not depend on the worker count: every job runs the same function on the same
inputs, a worker runs one job at a time, and results come back in job order.  A job goes only
to an idle worker (never into a queue behind a busy one), and this process takes the next job
itself meanwhile, so a map never waits for a worker that is busy elsewhere.  Where
``fork`` is not the platform's safe default (macOS, Windows), or inside a worker, everything
runs in this process.  The workers are forked when the pool opens: a caller with threads of its
own should open it while they hold no locks (the smoother's pool opens inside ``smooth``).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from multiprocessing.connection import Connection
from typing import Any, Generic, TypeVar

Result = TypeVar("Result")

_Call = tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]


class _Worker:
    """A forked process that runs one call at a time from its end of a pipe."""

    def __init__(self, siblings: Sequence[_Worker]) -> None:
        context = multiprocessing.get_context("fork")
        self.connection, child = context.Pipe()
        # The child closes its copies of the parent's ends, so it sees EOF when the parent goes.
        inherited = [self.connection, *(sibling.connection for sibling in siblings)]
        self.process = context.Process(target=_serve, args=(child, inherited), daemon=True)
        self.process.start()
        child.close()
        self.busy = False

    def send(self, call: _Call) -> bool:
        """Hand the worker a call; False if it has died."""
        try:
            self.connection.send(call)
        except (OSError, EOFError, ValueError):
            return False
        self.busy = True
        return True

    def receive(self) -> tuple[bool, Any]:
        """(ok, result or the worker's error); ok False and None if the worker died."""
        try:
            status, value = self.connection.recv()
        except (OSError, EOFError):
            self.busy = False
            return False, None
        self.busy = False
        if status == "error":
            raise RuntimeError(f"a smoother worker failed:\n{value}")
        return True, value

    def close(self) -> None:
        """Stop the worker; one still busy (a result nobody asked for) is terminated."""
        if not self.busy:
            with suppress(OSError, ValueError):
                self.connection.send(None)
            self.process.join(timeout=1.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join()
        self.connection.close()


def _serve(connection: Connection, inherited: list[Connection]) -> None:
    global _workers_list, _nested
    _workers_list, _nested = [], False  # a worker runs everything it is given itself
    for parent_end in inherited:
        parent_end.close()
    while True:
        try:
            call = connection.recv()
        except (EOFError, OSError):
            return
        if call is None:
            return
        function, args, kwargs = call
        try:
            reply: tuple[str, Any] = ("ok", function(*args, **kwargs))
        except Exception:  # the parent re-raises it, with the worker's traceback
            reply = ("error", traceback.format_exc())
        connection.send(reply)


_workers_list: list[_Worker] = []
_nested = False


def fork_available() -> bool:
    """Whether worker processes can be forked safely (Linux: fork is the default start method)."""
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


@contextmanager
def worker_pool(workers: int) -> Iterator[None]:
    """Run the :func:`parallel_map` calls inside on ``workers`` processes (this one included).

    Nested use keeps the outer pool; ``workers`` ≤ 1 (or no safe fork) runs everything here.
    """
    global _workers_list
    if workers <= 1 or _workers_list or not fork_available():
        yield
        return
    started: list[_Worker] = []
    for _ in range(workers - 1):
        started.append(_Worker(started))
    _workers_list = started
    try:
        yield
    finally:
        _workers_list = []
        for worker in started:
            worker.close()


DEFAULT_MAX_WORKERS = 4
"""The CLI's default pool is the CPUs this process may use, at most this many: a map rarely has
more independent solves than that."""


def default_workers() -> int:
    """Processes the CLI's batch smoother uses unless told (1 where workers cannot be forked)."""
    if not fork_available():
        return 1
    return max(1, min(DEFAULT_MAX_WORKERS, len(os.sched_getaffinity(0))))


def worker_count() -> int:
    """Processes the current pool runs jobs on (1 outside a pool)."""
    return len(_workers_list) + 1


def _idle() -> list[_Worker]:
    return [] if _nested else [worker for worker in _workers_list if not worker.busy]


def parallel_map(function: Callable[..., Result], jobs: Sequence[tuple[Any, ...]]) -> list[Result]:
    """``[function(*job) for job in jobs]``, the jobs spread over the current pool's processes.

    Jobs are taken in list order by whichever process is free (put the longest first): this one
    runs jobs itself while a thread per idle worker hands that worker the next job as soon as it
    has returned the last.  ``function`` and the jobs must pickle (a module-level function,
    plain data).
    """
    global _nested
    workers = _idle()
    if len(jobs) < 2 or not workers:
        return [function(*job) for job in jobs]
    results: list[Any] = [None] * len(jobs)
    lock = threading.Lock()
    following = [0]
    failures: list[BaseException] = []

    def take() -> int | None:
        with lock:
            index = following[0]
            if index >= len(jobs) or failures:
                return None
            following[0] = index + 1
            return index

    def feed(worker: _Worker) -> None:
        index = take()
        while index is not None:
            try:
                ok, value = worker.receive() if worker.send((function, jobs[index], {})) else (False, None)
            except BaseException as error:  # a job that failed there: raised here, below
                with lock:
                    failures.append(error)
                return
            if not ok:  # the worker died: this job is run here afterwards, the worker not used again
                results[index] = _UNFINISHED
                return
            results[index] = value
            index = take()

    feeders = [threading.Thread(target=feed, args=(worker,), daemon=True) for worker in workers]
    for feeder in feeders:
        feeder.start()
    # A map inside a job run here runs serially: the workers are this map's.
    _nested = True
    try:
        index = take()
        while index is not None:
            results[index] = function(*jobs[index])
            index = take()
    except BaseException:
        with lock:
            following[0] = len(jobs)
        raise
    finally:
        _nested = False
        for feeder in feeders:
            feeder.join()
    if failures:
        raise failures[0]
    for index, result in enumerate(results):
        if result is _UNFINISHED:
            results[index] = function(*jobs[index])
    return results


_UNFINISHED = object()
"""The result slot of a job whose worker died before it returned (the job is run here)."""


class Pending(Generic[Result]):
    """``function(*args, **kwargs)`` started on an idle worker now, its result taken when needed:
    ``result()`` waits for the worker, or runs it here if no worker was idle (or without a pool)."""

    def __init__(self, function: Callable[..., Result], *args: Any, **kwargs: Any) -> None:
        self._call: _Call | None = (function, args, kwargs)
        self._worker: _Worker | None = None
        idle = _idle()
        if idle and idle[0].send(self._call):
            self._worker = idle[0]
        self._value: Result | None = None

    def result(self) -> Result:
        if self._call is not None:
            function, args, kwargs = self._call
            ok, value = self._worker.receive() if self._worker is not None else (False, None)
            self._value = value if ok else function(*args, **kwargs)
            self._call, self._worker = None, None
        return self._value  # type: ignore[return-value]
