"""fmograph.smoother.parallel: jobs spread over forked workers, results as if run in order here."""

from __future__ import annotations

import os

import numpy as np
import pytest

from fmograph.smoother import parallel
from fmograph.smoother.parallel import Pending, default_workers, parallel_map, worker_count, worker_pool

needs_fork = pytest.mark.skipif(not parallel.fork_available(), reason="workers are forked on Linux only")


def _square_with_pid(value: int) -> tuple[int, int]:
    return value * value, os.getpid()


def _nested_sum(values: list[int]) -> int:
    """A job that maps again inside: it must run serially where it runs, not deadlock."""
    return sum(square for square, _ in parallel_map(_square_with_pid, [(v,) for v in values]))


def _fail(message: str) -> None:
    raise ValueError(message)


def test_without_a_pool_everything_runs_here() -> None:
    assert worker_count() == 1
    results = parallel_map(_square_with_pid, [(v,) for v in range(5)])
    assert [square for square, _ in results] == [0, 1, 4, 9, 16]
    assert {pid for _, pid in results} == {os.getpid()}
    with worker_pool(1):
        assert worker_count() == 1
    assert Pending(_square_with_pid, 3).result() == (9, os.getpid())


@needs_fork
def test_a_pool_spreads_the_jobs_and_keeps_their_order() -> None:
    jobs = [(v,) for v in range(40)]
    with worker_pool(2):
        assert worker_count() == 2
        results = parallel_map(_square_with_pid, jobs)
    assert worker_count() == 1
    assert [square for square, _ in results] == [v * v for v in range(40)]
    assert len({pid for _, pid in results}) == 2  # this process and its worker both ran some


@needs_fork
def test_a_map_inside_a_job_runs_serially_where_the_job_runs() -> None:
    chunks = [list(range(start, start + 4)) for start in range(0, 24, 4)]
    with worker_pool(2):
        sums = parallel_map(_nested_sum, [(chunk,) for chunk in chunks])
        nested_pool_workers = worker_count()
        with worker_pool(3):  # nested use keeps the outer pool
            assert worker_count() == nested_pool_workers
    assert sums == [sum(v * v for v in chunk) for chunk in chunks]


@needs_fork
def test_a_failing_job_raises_here_with_the_workers_traceback() -> None:
    with worker_pool(2), pytest.raises((RuntimeError, ValueError), match="broken input"):
        parallel_map(_fail, [("broken input",), ("broken input",)])
    with worker_pool(2):  # a fresh pool works after a failure
        assert [s for s, _ in parallel_map(_square_with_pid, [(2,), (3,)])] == [4, 9]


@needs_fork
def test_pending_runs_beside_this_process_and_an_unused_one_does_not_block_the_exit() -> None:
    with worker_pool(2):
        pending = Pending(_square_with_pid, 7)
        # The worker is busy with it: a map meanwhile runs here, without waiting.
        here = parallel_map(_square_with_pid, [(1,), (2,)])
        assert {pid for _, pid in here} == {os.getpid()}
        square, pid = pending.result()
        assert square == 49 and pid != os.getpid()
        Pending(np.arange, 10_000_000)  # never asked for: terminated with the pool
    assert worker_count() == 1


def test_the_default_pool_is_the_cpus_at_most_four() -> None:
    workers = default_workers()
    assert 1 <= workers <= parallel.DEFAULT_MAX_WORKERS
    if parallel.fork_available():
        assert workers == min(parallel.DEFAULT_MAX_WORKERS, len(os.sched_getaffinity(0)))
