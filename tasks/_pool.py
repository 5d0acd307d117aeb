"""Stage processes: independent stages of one pipeline run computed side by side.

The stages' work is Python- and torch-bound, so two stages in two threads of one process
would share one core. While the pipeline flow has stages that do not depend on each other
to compute (``ilc_study``, ``pretrain`` → ``online`` and ``baseline`` after ``ltv``), it
opens a :class:`StagePool` of ``ILCIRL_WORKERS`` processes (``spawn``; each imports the
stage code while the first stages still compute) and each such stage's core function runs
in one of them. Everything else stays in the flow's process: the key, the lock, the store
lookup and write, MLflow and Prefect, and the progress bar, which the worker feeds through
a queue. The MLflow logging of a finished stage runs in the pool's logging thread, so the
stages after it start at once; the flow waits for it before the run report. The core
function is the same call with the same seeds, so the artifact is the same bit for bit as
when it is computed in the flow's process (tested), wall-clock times aside.
"""

from __future__ import annotations

import atexit
import contextlib
import heapq
import itertools
import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any

from ilcirl_core.parallel import die_with_parent, one_blas_thread

if TYPE_CHECKING:
    from ilcirl_core.config import ExperimentConfig
    from ilcirl_core.stages import StageOutput

#: how long the pool waits after a stage asks for a worker, so that stages asking at the
#: same moment (their upstream finished) are started in the order of their priorities
_SETTLE_S = 0.1

#: how long a worker given back by a stage is kept from the less urgent stages that were
#: already waiting, for the stages its result lets start (they ask a moment later, once the
#: artifact is stored and Prefect has resolved their upstream)
_HANDOFF_S = 1.5

#: the progress queue of a worker process (set by :func:`_start_worker`)
_WORKER_QUEUE: Any = None

#: the pool the running pipeline flow opened, if any (see :func:`current_pool`)
_CURRENT: StagePool | None = None
_CURRENT_LOCK = threading.Lock()


def _start_worker(progress: Any) -> None:
    """Initializer of a worker: progress queue, one process per worker, stop with the parent."""
    global _WORKER_QUEUE
    _WORKER_QUEUE = progress
    os.environ["ILCIRL_WORKERS"] = "1"  # the seeds of a stage run one after the other here
    die_with_parent()


def warm_imports() -> int:
    """Import what the stages import (torch, SB3, CasADi, matplotlib) ahead of their turn,
    and what torch imports on its first optimizer (another second)."""
    import matplotlib

    matplotlib.use("Agg")
    import torch

    import ilcirl_core.stages.online
    import ilcirl_core.stages.pretrain  # noqa: F401

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    return os.getpid()


def _compute_in_worker(
    job: int,
    name: str,
    cfg: ExperimentConfig,
    tables: Mapping[str, Any],
    blobs: Mapping[str, Any],
) -> tuple[StageOutput, dict[str, bytes], float]:
    """A stage's core function and figures in a worker: ``(output, PNG figures, seconds)``."""
    import importlib

    from tasks._run import render_figures
    from tasks._stage import Upstream

    spec = importlib.import_module(f"tasks.{name}").SPEC
    up = Upstream(tables=tables, blobs=blobs)

    def progress(done: int, total: int) -> None:
        _WORKER_QUEUE.put((job, done, total))

    t0 = time.perf_counter()
    output = spec.compute(cfg, up, progress)
    seconds = time.perf_counter() - t0
    figures = render_figures(spec.figures(output, cfg, up)) if spec.figures is not None else {}
    return output, figures, seconds


class Turns:
    """Who gets the next free worker of ``workers``: of the stages waiting, the one with
    the highest priority (the longest work still ahead of it, :func:`critical_paths`).

    Two rules keep a greedy choice from delaying the critical path: stages that ask at the
    same moment are compared before either starts (``settle_s``), and a worker given back
    by a stage goes to the stages that ask after it was given back (those its result lets
    start) before it goes, after ``handoff_s``, to a less urgent stage that was waiting
    already. Without the second rule, a short stage waiting since the start took the
    worker ``pretrain`` gave back, and ``online`` waited for it.
    """

    def __init__(
        self, workers: int, settle_s: float = _SETTLE_S, handoff_s: float = _HANDOFF_S
    ) -> None:
        self.settle_s, self.handoff_s = settle_s, handoff_s
        self._free = int(workers)
        self._waiting: list[tuple[float, int]] = []
        self._asked: dict[int, float] = {}
        self._cond = threading.Condition()
        self._arrived = 0.0
        #: (priority, time) of the stage that last gave a worker back
        self._given_back = (float("-inf"), float("-inf"))
        self._ids = itertools.count()

    def _my_turn(self, entry: tuple[float, int]) -> bool:
        now = time.monotonic()
        if now - self._arrived < self.settle_s or self._free <= 0 or self._waiting[0] != entry:
            return False
        priority, at = self._given_back
        held = self._asked[entry[1]] < at and now - at < self.handoff_s
        return not (held and -entry[0] < priority)

    @contextlib.contextmanager
    def take(self, priority: float) -> Iterator[None]:
        """Hold a worker for the block, once it is this stage's turn."""
        entry = (-priority, next(self._ids))
        with self._cond:
            heapq.heappush(self._waiting, entry)
            self._arrived = self._asked[entry[1]] = time.monotonic()
            while not self._my_turn(entry):
                self._cond.wait(timeout=self.settle_s / 2)
            heapq.heappop(self._waiting)
            del self._asked[entry[1]]
            self._free -= 1
            self._cond.notify_all()
        try:
            yield
        finally:
            with self._cond:
                self._free += 1
                self._given_back = (priority, time.monotonic())
                self._cond.notify_all()


class StagePool:
    """``workers`` spawned processes computing stages; progress relayed to the caller.

    Parameters
    ----------
    workers
        Processes (at least 1).
    """

    def __init__(self, workers: int) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.workers = int(workers)
        self._progress = ctx.Queue()
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=ctx,
            initializer=_start_worker,
            initargs=(self._progress,),
        )
        self._jobs: dict[int, queue.SimpleQueue[tuple[int, int]]] = {}
        #: stage -> priority; among stages waiting for a worker, the highest goes first
        self.priorities: dict[str, float] = {}
        self._turns = Turns(self.workers)
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._bars: set[int] = set()
        self._relay = threading.Thread(target=self._relay_progress, daemon=True)
        self._relay.start()
        with one_blas_thread():  # the workers start here, and import at once
            for _ in range(self.workers):
                self._pool.submit(warm_imports)
        # MLflow logging of finished stages, one at a time (one SQLite writer), off the
        # critical path: the next stage starts as soon as the artifact is stored
        self._logging = ThreadPoolExecutor(max_workers=1, thread_name_prefix="stage-logging")
        self._logged: list[tuple[str, Future[Any]]] = []

    def _relay_progress(self) -> None:
        while not self._closed.is_set():
            try:
                job, done, total = self._progress.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):  # the queue is closed
                return
            with self._lock:
                inbox = self._jobs.get(job)
            if inbox is not None:
                inbox.put((done, total))

    def compute(
        self,
        name: str,
        cfg: ExperimentConfig,
        tables: Mapping[str, Any],
        blobs: Mapping[str, Any],
        progress: Callable[[int, int], None],
    ) -> tuple[StageOutput, dict[str, bytes], float]:
        """Compute stage ``name`` in a worker; ``progress`` is called in this thread.

        ``tables`` and ``blobs`` are the upstream stages' (plain dicts). Returns the
        output, the rendered figures and the compute time; a worker's exception is raised
        here.
        """
        job = next(self._ids)
        if job == 0:  # the flow's process waits from now on: a good time to import
            self.defer(_warm_logging_imports, "importing what the stage logging needs")
        inbox: queue.SimpleQueue[tuple[int, int]] = queue.SimpleQueue()
        with self._lock:
            self._jobs[job] = inbox
        try:
            with self._turns.take(self.priorities.get(name, 0.0)):
                try:
                    fut: Future[Any] = self._pool.submit(
                        _compute_in_worker, job, name, cfg, _plain(tables), _plain(blobs)
                    )
                except RuntimeError as err:  # the pool shut down meanwhile
                    self._raise_if_stopped(name, err)
                    raise
                while True:
                    try:
                        progress(*inbox.get(timeout=0.2))
                    except queue.Empty:
                        if fut.done():
                            break
                while not inbox.empty():
                    progress(*inbox.get())
                try:
                    return fut.result()
                except (BrokenProcessPool, CancelledError) as err:
                    self._raise_if_stopped(name, err)
                    raise
        finally:
            with self._lock:
                self._jobs.pop(job, None)

    def _raise_if_stopped(self, name: str, err: BaseException) -> None:
        """Raise :class:`StagePoolStopped` for ``err`` if the pool was closed (the run is
        stopping: the stage is not at fault)."""
        if self._closed.is_set():
            msg = f"{name}: not computed, the run's stage processes were stopped"
            raise StagePoolStopped(msg) from err

    def defer(self, fn: Callable[[], object], what: str) -> None:
        """Run ``fn`` in the logging thread; :meth:`finish_logging` waits for it."""
        self._logged.append((what, self._logging.submit(fn)))

    def finish_logging(self, raise_errors: bool = True) -> None:
        """Wait for every deferred call; raise the first one's error (after all ended)."""
        errors = []
        for what, fut in self._logged:
            err = fut.exception()
            if err is not None:
                errors.append((what, err))
        self._logged.clear()
        if errors and raise_errors:
            what, err = errors[0]
            raise RuntimeError(f"{what} failed: {type(err).__name__}: {err}") from err

    def claim_bar(self) -> int:
        """The lowest terminal line free for a progress bar (release it when done)."""
        with self._lock:
            slot = next(i for i in itertools.count() if i not in self._bars)
            self._bars.add(slot)
            return slot

    def release_bar(self, slot: int) -> None:
        """Free a line claimed by :meth:`claim_bar`."""
        with self._lock:
            self._bars.discard(slot)

    def close(self, abort: bool = False) -> None:
        """Stop the workers once their computations ended and the deferred logging calls
        are done; with ``abort`` (the run is failing or interrupted), stop them at once:
        a stage still computing is killed, its result would be thrown away anyway. Idle
        workers are ended with SIGTERM rather than asked to exit: they hold nothing (the
        flow's process stores every result), and their interpreter's teardown took 1.3 s
        at the end of every run."""
        self._closed.set()
        if abort:
            procs = list(getattr(self._pool, "_processes", {}).values())
            for proc in procs:
                with contextlib.suppress(Exception):
                    proc.kill()
            for proc in procs:  # reaped here, not left as zombies for whoever inherits them
                with contextlib.suppress(Exception):
                    proc.join(timeout=1.0)
        elif not self._jobs:  # every computation returned: idle workers need no teardown
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()  # SIGTERM: gone at once, not after unloading torch
        self._pool.shutdown(wait=not abort, cancel_futures=True)
        self._logging.shutdown(wait=True)
        self._relay.join(timeout=1.0)
        self._progress.close()


class StagePoolStopped(RuntimeError):
    """A stage's computation ended because the run is stopping (interrupted, or failing
    elsewhere) and its stage processes were stopped."""


def _warm_logging_imports() -> None:
    """Import, in the logging thread, what the MLflow logging of a stage imports on first
    use (the deployable controller's torch code for ``online``), so that it is not done
    after the last stage."""
    import tasks.controller_model  # noqa: F401


def _plain(mapping: Mapping[str, Any]) -> dict[str, Any]:
    """Read-only mappings (``Upstream``'s) as plain dicts: only those can be pickled."""
    return {k: dict(v) if isinstance(v, Mapping) else v for k, v in mapping.items()}


def concurrent_stages(
    names: Sequence[str], upstream: Mapping[str, Sequence[str]]
) -> tuple[set[str], int]:
    """Which of the stages ``names`` (to compute, in run order) can run beside another,
    and how many at most run at once.

    Two stages can run side by side when neither is upstream of the other (directly or
    through other stages). Returns those stages and the size of the largest set of
    mutually independent stages (a greedy bound, exact for the pipeline's graphs).
    """
    ancestors: dict[str, set[str]] = {}
    for n in names:
        anc: set[str] = set()
        for u in upstream.get(n, ()):
            anc |= {u} | ancestors.get(u, set())
        ancestors[n] = anc

    def related(a: str, b: str) -> bool:
        return a in ancestors[b] or b in ancestors[a]

    side = {a for a in names for b in names if a != b and not related(a, b)}
    width = 0
    for start in names:
        group = [start]
        for n in names:
            if n not in group and all(not related(n, g) for g in group):
                group.append(n)
        width = max(width, len(group))
    return side, width


#: a pool started ahead of the flow (:func:`prestart`), taken by the next :func:`stage_pool`
_READY: StagePool | None = None


def prestart(workers: int) -> None:
    """Start the stage processes now, for the flow this process is about to run.

    ``ilcirl run`` calls it before it starts the temporary Prefect server, so that the
    workers import torch and the stage code while the server boots. The next
    :func:`stage_pool` with as many workers takes this pool; one left unused is closed when
    the process ends.
    """
    global _READY
    with _CURRENT_LOCK:
        if _READY is None:
            _READY = StagePool(workers)
            atexit.register(_close_unused)


def _close_unused() -> None:
    global _READY
    with _CURRENT_LOCK:
        pool, _READY = _READY, None
    if pool is not None:
        pool.close()


def critical_paths(
    names: Sequence[str], upstream: Mapping[str, Sequence[str]], seconds: Mapping[str, float]
) -> dict[str, float]:
    """For each stage of ``names`` (in run order), its estimated seconds plus the longest
    chain of stages after it: how long the run lasts at least once it starts."""
    after: dict[str, float] = {}
    for n in reversed(names):
        later = [after[m] for m in names if n in upstream.get(m, ()) and m in after]
        after[n] = float(seconds.get(n, 0.0)) + max(later, default=0.0)
    return after


def estimated_wall(
    names: Sequence[str],
    upstream: Mapping[str, Sequence[str]],
    seconds: Mapping[str, float],
    workers: int,
) -> float:
    """How long the stages ``names`` (in run order) take on ``workers`` processes, each
    stage its estimated ``seconds``: list scheduling as the stage pool does it (whenever a
    process is free, of the stages whose upstream is done the one with the longest
    :func:`critical_paths` starts). Stages not in ``names`` count as done."""
    paths = critical_paths(names, upstream, seconds)
    waiting, done = list(names), set()
    running: list[tuple[float, str]] = []  # a heap of (finish, name)
    now, free = 0.0, max(int(workers), 1)
    while waiting or running:
        ready = [
            n for n in waiting if all(u in done or u not in paths for u in upstream.get(n, ()))
        ]
        for n in sorted(ready, key=lambda n: -paths[n])[:free]:
            waiting.remove(n)
            heapq.heappush(running, (now + float(seconds.get(n, 0.0)), n))
            free -= 1
        if not running:  # nothing can start: the stages left wait on each other (a cycle)
            raise ValueError(f"stages {waiting} wait on each other")
        now, n = heapq.heappop(running)
        done.add(n)
        free += 1
    return now


def side_by_side(
    computing: Sequence[str], upstream: Mapping[str, Sequence[str]]
) -> tuple[set[str], int]:
    """The stages of ``computing`` that can run beside another, and the processes to use
    for them: ``ILCIRL_WORKERS``, at most as many as can run at once (1: one after the
    other, no pool)."""
    from tasks._work import pipeline_workers

    side, width = concurrent_stages(computing, upstream)
    return side, min(pipeline_workers(), width) if side else 1


@contextlib.contextmanager
def stage_pool(workers: int) -> Iterator[StagePool]:
    """Open a :class:`StagePool` as the current one (:func:`current_pool`) for a while
    (the pool of :func:`prestart`, if it has ``workers`` processes)."""
    global _CURRENT, _READY
    with _CURRENT_LOCK:
        pool, _READY = (_READY, None) if _READY and _READY.workers == workers else (None, _READY)
    pool = pool or StagePool(workers)
    with _CURRENT_LOCK:
        _CURRENT = pool
    try:
        yield pool
    except BaseException:
        with _CURRENT_LOCK:
            _CURRENT = None
        pool.close(abort=True)
        raise
    with _CURRENT_LOCK:
        _CURRENT = None
    pool.close()


def bar_position() -> int | None:
    """A terminal line for a stage's progress bar while stages run side by side (claimed
    from the current pool; :func:`release_bar_position` frees it), else ``None``."""
    pool = _CURRENT
    return None if pool is None else pool.claim_bar()


def release_bar_position(slot: int | None) -> None:
    """Free a line of :func:`bar_position`."""
    pool = _CURRENT
    if pool is not None and slot is not None:
        pool.release_bar(slot)


def current_pool() -> StagePool | None:
    """The pool of the pipeline flow running in this process, if it opened one."""
    return _CURRENT
