"""Does the sweep scale with Dask workers? The same small grid on 1 and 2 workers.

The benchmark works in a data folder of its own (``ILCIRL_DATA_DIR`` in a temporary
folder: a Prefect database holding only its own runs, its sweep summaries not in the
repository's ``data/``), whose Prefect database is created before the first timed run;
each run uses a fresh, empty artifact store (so every stage computes) and no MLflow.
The default grid is the quick config with fewer episodes (``SMALL``: each stage takes
about a second, so the fixed costs of a sweep weigh most); ``--grid quick`` runs the quick
config as it is.

The host's speed drifts by ±20 % from one run to the next, so ``--repeat N`` runs N pairs
(alternating which run of a pair goes first) and prints both the ratio of the medians and
the median of the pairs' ratios.

Each run also prints where its time went: its head (from the call to the first branch
task's start: the Prefect server's boot, beside the shared ``rto`` and ``ltv``), its branch
phase (to the last task's end) and its tail (the summary, closing the cluster); the CPU
seconds of its Dask workers, of the Prefect server and of this process (sampled every
0.2 s); and how many cores were busy on average. From the 1-worker run it prints two bounds
on the ratio: a perfect split (that run's branch phase halved, its head and tail as they
are), and the cores over the cores its own processes kept busy (its CPU work spread over
both cores without a gap; a bound only while the 2-worker run's processes do no less CPU
work, which the line shows, and while no other load slows the 1-worker run). The task
runs' times are read from the benchmark's Prefect database once the pairs are done (one
more, untimed start of the server).

Run: ``.venv/bin/python benchmarks/bench_sweep.py [--grid small|quick] [--repeat N]
[--seeds 0 1] [--scenarios paper stationary]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

PAGE = 200  # task runs read from the Prefect API per call
SMALL = ("ilc.batches=6", "pretrain.episodes=4", "pretrain.bc_batches=4", "online.episodes=8")
GRIDS: dict[str, tuple[str, ...]] = {"small": SMALL, "quick": ()}


@dataclass
class Run:
    """One timed sweep: wall time, its start and end (``time.time``), CPU seconds by kind
    of process, the mean number of busy cores."""

    workers: int
    wall: float = 0.0
    start: float = 0.0
    end: float = 0.0
    cpu: dict[str, list[float]] = field(default_factory=dict)
    busy_cores: float = 0.0


def _kind(proc: psutil.Process) -> str:
    argv = proc.cmdline()
    if argv[1:3] == ["-m", "uvicorn"]:  # not its supervisor, whose arguments name it too
        return "server"
    if any("spawn_main(" in a for a in argv[1:4]):  # a Dask worker, spawned by its nanny
        return "worker"
    return "other"


class CpuSampler:
    """CPU seconds of this process's children by kind (the last value seen of each, every
    0.2 s) and the machine's busy cores, from start to stop."""

    def __init__(self) -> None:
        self._last: dict[int, tuple[str, float]] = {}
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        me = psutil.Process()
        while not self._halt.wait(0.2):
            for child in me.children(recursive=True):
                try:
                    t = child.cpu_times()
                    kind = self._last.get(child.pid, (None, 0.0))[0] or _kind(child)
                    self._last[child.pid] = (kind, t.user + t.system)
                except psutil.Error:  # gone between listing and reading
                    continue

    def __enter__(self) -> CpuSampler:
        self._own0 = sum(psutil.Process().cpu_times()[:2])
        self._machine0 = psutil.cpu_times()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        self._thread.join()
        self.own = sum(psutil.Process().cpu_times()[:2]) - self._own0
        m1, m0 = psutil.cpu_times(), self._machine0
        idle = (m1.idle + m1.iowait) - (m0.idle + m0.iowait)
        self.busy_cores = (psutil.cpu_count() or 1) * (1 - idle / (sum(m1) - sum(m0)))

    def by_kind(self) -> dict[str, list[float]]:
        out: dict[str, list[float]] = {"this process": [self.own]}
        for kind, cpu in self._last.values():
            out.setdefault(kind, []).append(cpu)
        return out


def timed_sweep(
    workers: int, seeds: list[int], scenarios: list[str], overrides: tuple[str, ...] = SMALL
) -> Run:
    """One sweep with ``workers`` Dask workers on an empty store: its wall time, CPU."""
    from flows.sweep import run_sweep

    run = Run(workers)
    with tempfile.TemporaryDirectory(prefix="ilcirl-bench-") as tmp:
        os.environ["ILCIRL_ARTIFACT_ROOT"] = str(Path(tmp) / "artifacts")
        with CpuSampler() as cpu:
            run.start, t0 = time.time(), time.perf_counter()
            run_sweep(
                str(Path(__file__).resolve().parents[1] / "configs" / "quick.yaml"),
                scenarios,
                seeds,
                overrides=overrides,
                workers=workers,
                track=False,
            )
            run.wall, run.end = time.perf_counter() - t0, time.time()
    run.cpu, run.busy_cores = cpu.by_kind(), cpu.busy_cores
    return run


def task_times(runs: list[Run]) -> list[list[tuple[str, float, float]]]:
    """Each run's task runs (name, start, end; ``time.time``) from the benchmark's Prefect
    database: the task runs of the flow run that started within the run."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
    from prefect.client.schemas.sorting import FlowRunSort

    from tasks.prefect_server import prefect_api

    def every(read: Any, **kw: Any) -> list[Any]:  # the server returns at most a page
        found: list[Any] = []
        while page := read(limit=PAGE, offset=len(found), **kw):
            found += page
            if len(page) < PAGE:
                break
        return found

    out = []
    with prefect_api(), get_client(sync_client=True) as client:
        flows = every(client.read_flow_runs, sort=FlowRunSort.START_TIME_ASC)
        for run in runs:
            ids = [
                f.id
                for f in flows
                if f.start_time and run.start <= f.start_time.timestamp() <= run.end
            ]
            if not ids:
                raise SystemExit(f"no flow run of the {run.workers}-worker run in the database")
            filt = FlowRunFilter(id=FlowRunFilterId(any_=ids))
            out.append(
                sorted(
                    (t.name, t.start_time.timestamp(), t.end_time.timestamp())
                    for t in every(client.read_task_runs, flow_run_filter=filt)
                    if t.start_time and t.end_time
                )
            )
    return out


def phases(run: Run, tasks: list[tuple[str, float, float]]) -> tuple[float, float, float]:
    """Head (call to the first branch task's start), branch phase (to the last task's
    end) and tail (to the return) of ``run``, in seconds."""
    from flows.sweep import SHARED

    own = [t for t in tasks if not t[0].startswith(SHARED)]
    first, last = min(t[1] for t in own), max(t[2] for t in tasks)
    return first - run.start, last - first, run.end - last


def describe(run: Run, tasks: list[tuple[str, float, float]]) -> str:
    head, branches, tail = phases(run, tasks)
    cpu = ", ".join(
        f"{kind} {' + '.join(f'{c:.1f}' for c in sorted(cs, reverse=True))}"
        for kind, cs in sorted(run.cpu.items())
        if kind != "other" or sum(cs) >= 0.5
    )
    return (
        f"{run.workers} worker(s): {run.wall:.1f} s = head {head:.1f} + branches {branches:.1f}"
        f" + tail {tail:.1f} s; CPU s: {cpu}; {run.busy_cores:.2f} cores busy"
    )


def prepare_data_folder() -> Path:
    """A temporary data folder for the whole benchmark, with its Prefect database made
    (migrated or copied) by one untimed start of the temporary server."""
    data = Path(tempfile.mkdtemp(prefix="ilcirl-bench-data-"))
    os.environ["ILCIRL_DATA_DIR"] = str(data)  # before anything imports Prefect
    from tasks.prefect_server import prefect_api

    with prefect_api():
        pass
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--scenarios", nargs="+", default=["paper", "stationary"])
    ap.add_argument("--grid", choices=sorted(GRIDS), default="small")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="pairs of runs (1 worker and 2; every other pair starts with 2), medians printed",
    )
    args = ap.parse_args()
    print(f"data folder: {prepare_data_folder()}")
    runs: dict[int, list[Run]] = {1: [], 2: []}
    for i in range(args.repeat):
        for workers in (1, 2) if i % 2 == 0 else (2, 1):  # a drifting host hits both alike
            runs[workers].append(timed_sweep(workers, args.seeds, args.scenarios, GRIDS[args.grid]))
        t1, t2 = runs[1][-1].wall, runs[2][-1].wall
        print(f"pair {i + 1}: {t1:.1f} s / {t2:.1f} s = {t1 / t2:.2f}x", flush=True)
    walls = {w: [r.wall for r in rs] for w, rs in runs.items()}
    t1, t2 = (statistics.median(walls[w]) for w in (1, 2))
    pairs = statistics.median(a / b for a, b in zip(walls[1], walls[2], strict=True))
    times = task_times(runs[1] + runs[2])
    bounds = []
    print("where the time went (head: to the first branch task; tail: after the last task):")
    for i in range(args.repeat):
        one, two = runs[1][i], runs[2][i]
        t_one, t_two = times[i], times[args.repeat + i]
        head, branches, tail = phases(one, t_one)
        bounds.append(one.wall / (head + branches / 2 + tail))
        print(f"pair {i + 1}: {describe(one, t_one)}")
        print(f"        {describe(two, t_two)}")
        print(f"        a perfect split of the 1-worker run's branch phase: {bounds[-1]:.2f}x")
        cpu1, cpu2 = (sum(map(sum, r.cpu.values())) for r in (one, two))
        cores = psutil.cpu_count() or 1
        print(
            f"        CPU of the runs' own processes: {cpu1:.1f} s in {one.wall:.1f} s"
            f" ({cpu1 / one.wall:.2f} cores) and {cpu2:.1f} s; while two workers do no less"
            f" CPU work than one, no split beats {cores} / {cpu1 / one.wall:.2f} ="
            f" {cores * one.wall / cpu1:.2f}x"
        )
    n = len(args.seeds) * len(args.scenarios)
    print(f"grid {args.grid!r} {GRIDS[args.grid]}: {len(args.scenarios)} scenarios x ", end="")
    print(f"{len(args.seeds)} seeds = {n} branches, median of {args.repeat}")
    print(f"1 worker : {t1:7.1f} s")
    print(f"2 workers: {t2:7.1f} s")
    print(f"speed-up : {t1 / t2:7.2f}x (medians); {pairs:.2f}x (median of the pairs' ratios)")
    print(f"perfect split of the 1-worker branch phase: {statistics.median(bounds):.2f}x (median)")


if __name__ == "__main__":
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    main()
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")
