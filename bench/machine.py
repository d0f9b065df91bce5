"""What the machine gives a benchmark now: how many cores' worth of work two processes get done.

Virtual machines' CPUs may be hyperthreads of one core or shared with other guests, so "2 CPUs"
can mean anything from one core's throughput to two.  ``parallel_capacity`` times a pure-Python
loop in this process and then twice at once in two forked processes; one core's worth is 1.0.
"""

from __future__ import annotations

import multiprocessing
import time

LOOP_ITERATIONS = 10_000_000


def _loop(_: int) -> int:
    total = 0
    for value in range(LOOP_ITERATIONS):
        total += value
    return total


def parallel_capacity(processes: int = 2) -> float:
    """Cores' worth of throughput ``processes`` processes get together (1.0 = one core)."""
    start = time.perf_counter()
    _loop(0)
    alone = time.perf_counter() - start
    with multiprocessing.get_context("fork").Pool(processes) as pool:
        start = time.perf_counter()
        pool.map(_loop, range(processes))
        together = time.perf_counter() - start
    return processes * alone / together
