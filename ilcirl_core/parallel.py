"""Run independent pieces of a stage in separate processes, results in order.

The stages' work is Python- and torch-bound, so threads do not help; each piece runs in a
fresh (``spawn``) process with one torch thread and is seeded on its own, so the results
are bit-identical to running the pieces one after the other in this process. Worker
processes also get one BLAS thread (:func:`one_blas_thread`): two processes each running
OpenBLAS on two threads over two cores spend a quarter of their time waiting on each
other (measured: 13-15 s instead of 11 s for the same online run, identical results).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


#: the thread counts of the BLAS and OpenMP runtimes, as worker processes get them
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Processes started in this block run BLAS on one thread (their environment says so
    when numpy loads); this process's environment is restored afterwards."""
    saved = {k: os.environ.get(k) for k in ONE_BLAS_THREAD}
    os.environ.update(ONE_BLAS_THREAD)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def blas_on_one_thread() -> Iterator[None]:
    """This process's BLAS on one thread inside the block (restored after).

    What a stage computes must not depend on where it runs: in a worker process (one BLAS
    thread, :func:`one_blas_thread`) or in the run's own process, whose OpenBLAS would
    otherwise use every core. Most products give the same bits on any number of threads,
    but not all: the informer's study of a fed-batch plant with two inputs gave results
    1e-14 apart on one and on two threads.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def die_with_parent(poll_s: float = 0.1) -> None:
    """In a worker process: exit as soon as the process that started it is gone.

    A worker whose parent was killed (``kill -9``, OOM) would otherwise compute on for
    nobody. A daemon thread compares the parent's pid with the one at start.
    """
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


def run_in_order(
    fn: Callable[[T], R],
    items: Sequence[T],
    workers: int = 1,
    on_done: Callable[[int], None] | None = None,
) -> list[R]:
    """``[fn(item) for item in items]``, in up to ``workers`` processes.

    Parameters
    ----------
    fn
        A picklable function (module level, or a ``functools.partial`` of one).
    items
        Its arguments, one call each.
    workers
        Processes to use; 1 (or a single item) runs everything in this process.
    on_done
        Called with the number of finished items after each one.
    """
    if workers <= 1 or len(items) <= 1:
        out = []
        for i, item in enumerate(items):
            out.append(fn(item))
            if on_done is not None:
                on_done(i + 1)
        return out
    ctx = multiprocessing.get_context("spawn")
    results: dict[int, R] = {}
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(items)), mp_context=ctx, initializer=die_with_parent
    )
    with pool:
        with one_blas_thread():  # the processes start at the first submissions
            futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if on_done is not None:
                on_done(len(results))
    return [results[i] for i in range(len(items))]
