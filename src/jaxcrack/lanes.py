"""Independent lanes on host threads: step runners to their ends, ``workers`` at a time.

Behind ``simulate_batch(..., lanes="threads")``. A compiled step releases the GIL while it runs,
so lanes on threads compute at once on the CPU cores, and none waits for another (unlike
vmapped lanes, whose loops run until their slowest lane is done). Anything with ``step()`` and
``finished`` is a runner here (:class:`jaxcrack.invasion.Runner`).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["cpu_cores", "run_to_end"]


def cpu_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def run_to_end(runners, workers: int, on_events=None) -> None:
    """Step every runner until it is finished, on ``workers`` threads; a thread that finishes
    its runner takes the next. ``on_events(n)`` (optional) is called, under a lock, with the
    number of events of each step that made some. The first error (or an interrupt) stops the
    other runners at their next step boundary and is raised.

    BLAS is held to one thread meanwhile (``threadpoolctl``): the LAPACK calls of a compiled
    step (the block-Cholesky factorisations) and SciPy's SuperLU run on OpenBLAS, whose own
    threads would take the cores from the other lanes. Measured at 24x24 (8 seeds, 150 events,
    ``auto-current``, 2 cores): 0.95x the serial loop with OpenBLAS's threads, 2.17x without.
    """
    from threadpoolctl import threadpool_limits

    lock, stop = threading.Lock(), threading.Event()

    def report(new):
        if on_events is not None and new:
            with lock:
                on_events(len(new))

    def run(r):
        while not r.finished and not stop.is_set():
            report(r.step())

    with threadpool_limits(limits=1, user_api="blas"):
        if runners and not runners[0].finished:
            # The first step compiles; the other lanes then find the program in the cache.
            report(runners[0].step())
        with ThreadPoolExecutor(max_workers=max(1, min(workers, len(runners)))) as pool:
            futures = [pool.submit(run, r) for r in runners]
            try:
                for f in futures:
                    f.result()
            finally:
                stop.set()
