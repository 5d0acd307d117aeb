"""The multi-seed, multi-scenario sweep on a Dask cluster (``prefect-dask``).

Every branch (scenario × seed) is the pipeline's stages submitted as Prefect tasks to a
:class:`prefect_dask.DaskTaskRunner`: a temporary local cluster by default, an existing
scheduler with ``address="tcp://…"``. The shared stages ``rto`` and ``ltv`` do not read the
seed or the scenario's fields, so they have one key: they are computed once and every branch
reuses them. Each stage is cached in the artifact store like in ``flows/pipeline.py``.

Every task carries the addresses it needs (the artifact store's URL, the tracking URI;
Prefect carries its API URL itself), so workers on other machines use the same store as
this process; for a remote scheduler, :mod:`flows.remote` refuses up front the settings the
workers could not reach.

Stage tasks on the workers do not write to MLflow (several processes on one SQLite store
would contend); the flow process logs one parent run for the sweep, one child per branch and
the summary once everything is done. The analysis itself is :mod:`flows.sweep_summary`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
from prefect import flow
from prefect.logging import get_run_logger

from flows.registry import Stage, critical_path_seconds, load_stages, stage_keys
from flows.store_run import NO_FLOW_RUN, prefect_unneeded
from flows.sweep_grid import Branch, SweepError, branch_configs, scenarios_of, sweep_key
from flows.sweep_summary import branch_rows, episode_figures, summarize, summary_markdown
from flows.sweep_workers import run_in_order
from tasks._prefect import source_of
from tasks._stage import default_store
from tasks.prefect_artifacts import STATE_NAMES
from tasks.prefect_server import drain_prefect_services_async, prefect_api
from tasks.settings import Services, get_settings, prefect_console_format
from tasks.store import Manifest
from tasks.tracking import Tracker

if TYPE_CHECKING:
    from prefect_dask import DaskTaskRunner

    from ilcirl_core.config import ExperimentConfig

__all__ = [
    "Branch",
    "SweepError",
    "branch_configs",
    "run_sweep",
    "scenarios_of",
    "summarize",
    "sweep_flow",
    "sweep_key",
]

log = logging.getLogger("ilcirl.sweep")

#: stages computed once for the whole sweep (they read neither seed nor scenario fields)
SHARED = ("rto", "ltv")


def make_task_runner(address: str | None, workers: int) -> DaskTaskRunner:
    """A :class:`prefect_dask.DaskTaskRunner`: local cluster of ``workers`` single-thread
    processes, or the existing scheduler at ``address``."""
    from prefect_dask import DaskTaskRunner

    if address:
        return DaskTaskRunner(address=address)
    return DaskTaskRunner(cluster_kwargs=_local_cluster_kwargs(workers))


def _local_cluster_kwargs(workers: int) -> dict[str, Any]:
    return {
        "n_workers": int(workers),
        "threads_per_worker": 1,
        "processes": True,
        "dashboard_address": None,
        # its task runs' lines look like this process's; progress as log lines, not bars
        "env": {**prefect_console_format(), "ILCIRL_PROGRESS": "log"},
    }


def start_local_cluster(workers: int) -> Any:
    """A local Dask cluster of ``workers`` single-thread processes. What they do before
    their first stage task: :class:`SharedAhead` and :func:`warm_workers`."""
    from distributed import LocalCluster

    return LocalCluster(**_local_cluster_kwargs(workers))


class SharedAhead:
    """The shared stages computed on a local cluster's first worker while the Prefect
    server boots (:func:`flows.sweep_workers.compute_shared`), before the flow starts.

    The flow's own tasks of these stages then read them from the store; what this did is
    logged and written to the sweep's ``sweep.json`` (``shared_ahead``). A failure here is
    only logged: the flow's tasks compute the stages again and report the error as a
    failed task.
    """

    def __init__(self, cluster: Any, cfg: ExperimentConfig, store_url: str) -> None:
        from distributed import Client

        from flows.sweep_workers import compute_shared

        self.client = Client(cluster)
        self.first = next(iter(self.client.scheduler_info()["workers"]))
        self.future = self.client.submit(
            compute_shared, cfg, store_url, SHARED, workers=[self.first], pure=False
        )

    def result(self) -> list[dict[str, Any]]:
        """Wait for the stages, then warm the worker that computed them up
        (:func:`warm_workers`); ``[]`` (and a warning) if computing them failed."""
        try:
            done = self.future.result()
            warm_workers(self.client, [self.first])
        except Exception as err:
            log.warning("the shared stages failed ahead of the flow (%s); it computes them", err)
            return []
        finally:  # no idle client of ours is connected while the flow runs and the cluster closes
            self.close()
        what = ", ".join(f"{d['stage']} {d['source']} ({d['seconds']:.1f} s)" for d in done)
        log.info("shared stages, on a worker while the Prefect server started: %s", what)
        return done

    def warm_others(self) -> None:
        """:func:`warm_workers` for every worker but the one computing the shared stages
        (which :meth:`result` warms up after them)."""
        others = [w for w in self.client.scheduler_info()["workers"] if w != self.first]
        warm_workers(self.client, others)

    def close(self) -> None:
        """Let go of the computation (cancelled if still running) and its client; closing
        again does nothing."""
        self.future.release()
        self.client.close()


def warm_workers(client: Any, workers: list[str]) -> None:
    """Have those of ``workers`` still in ``client``'s cluster run
    :func:`flows.sweep_workers.warm_in_loop`, without waiting for it.

    Called once the Prefect server is up for the workers not computing the shared stages,
    and for the first worker once it has computed them, so that a worker is warmed only
    while it runs no task: while the server boots, the server and the first worker's
    shared stages (:class:`SharedAhead`, which import only what they need) fill both
    cores; afterwards the workers import Prefect's task engine, the stage tasks, torch,
    SB3 and CasADi on the core the server no longer needs.
    """
    from flows.sweep_workers import warm_in_loop

    present = [w for w in workers if w in client.scheduler_info()["workers"]]
    if not present:
        return
    try:
        client.run(warm_in_loop, workers=present, wait=False)
    except Exception as err:  # a worker gone meanwhile: its tasks import what they need
        log.debug("workers %s not warmed up: %s", present, err)


class _DropNote(logging.Filter):
    """Drop the log records whose message starts with ``prefix``."""

    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.prefix)


def close_local_cluster(cluster: Any) -> None:
    """Close a sweep's local cluster without Dask's warning that a worker "still alive
    after 4.0 seconds" is killed: by then every result and log is in, and a loaded host
    takes that long to tear down an interpreter that imported torch."""
    nanny_log = logging.getLogger("distributed.nanny")
    note = _DropNote("Worker process still alive after")
    nanny_log.addFilter(note)
    try:
        cluster.close()
    finally:
        nanny_log.removeFilter(note)


@contextlib.contextmanager
def dask_notes_quiet(local: bool = True) -> Iterator[None]:
    """Keep Dask's INFO notes off the terminal while a sweep runs: the scheduler's and the
    nannies' of the local cluster (which run in this process: every worker that
    registers, every client that connects, every comm that closes) and a client's
    "Batched Comm Closed", with its traceback, when its scheduler closes at the end. This
    is what Dask's ``LocalCluster`` means to do (``silence_logs=WARNING``) but does only
    while it starts. Warnings and errors still show. With ``local``, also the link to a
    dashboard the local cluster does not have."""
    import distributed  # noqa: F401  (its import sets the level this overrides)

    dask_log = logging.getLogger("distributed")
    runner_log = logging.getLogger("prefect.task_runner.dask")
    # a local sweep's cluster has no dashboard (dashboard_address=None), though
    # prefect-dask prints its link all the same
    no_link = _DropNote("The Dask dashboard is available")
    old = dask_log.level
    dask_log.setLevel(max(old, logging.WARNING))
    if local:
        runner_log.addFilter(no_link)
    try:
        yield
    finally:
        dask_log.setLevel(old)
        runner_log.removeFilter(no_link)


def check_remote(address: str, track: bool = True) -> None:
    """Refuse a remote scheduler whose workers could not reach this run's servers.

    Raises
    ------
    SweepError
        If no scheduler answers at ``address`` (:func:`flows.remote.scheduler_problem`),
        or one line per setting that must change (:func:`flows.remote.remote_problems`).
    """
    from flows.remote import remote_problems, scheduler_problem

    unreachable = scheduler_problem(address)
    if unreachable:
        raise SweepError(unreachable)
    problems = remote_problems(address, get_settings(), track)
    if problems:
        raise SweepError("\n".join(problems))


def run_sweep(
    config_path: str,
    scenarios: Sequence[str],
    seeds: Sequence[int],
    overrides: Sequence[str] = (),
    address: str | None = None,
    workers: int = 2,
    track: bool = True,
) -> dict[str, Any]:
    """Validate the grid, then run :func:`sweep_flow` on a Dask task runner: the existing
    scheduler at ``address``, or a local cluster of ``workers`` processes started while
    the temporary Prefect server boots, the first of which computes the shared stages
    meanwhile (:class:`SharedAhead`).

    Returns the flow's result: the output folder, the sweep key, the MLflow run id and the
    wall time.
    """
    t0 = time.perf_counter()
    branches = branch_configs(config_path, scenarios, seeds, overrides)  # fail fast
    if address:
        check_remote(address, track)
    if track:  # an unreachable tracking server fails here, before any compute
        Tracker().check()
    if can_skip_prefect(branches):
        asked = SweepRecord(
            str(config_path), list(scenarios), [int(s) for s in seeds], list(overrides), t0
        )
        return sweep_from_store(asked, branches, track)
    local: list[Any] = []
    ahead: list[SharedAhead] = []

    def while_prefect_starts() -> None:  # the cluster starts while the server boots
        if not address:
            local.append(start_local_cluster(workers))
            ahead.append(SharedAhead(local[0], branches[0].cfg, get_settings().store_url))

    with dask_notes_quiet(local=not address), prefect_api(while_starting=while_prefect_starts):
        try:
            for a in ahead:
                a.warm_others()
            done = [d for a in ahead for d in a.result()]
            scheduler = address or local[0].scheduler_address
            runner = make_task_runner(scheduler, workers)
            return sweep_flow.with_options(task_runner=runner)(
                config_path=str(config_path),
                scenarios=list(scenarios),
                seeds=[int(s) for s in seeds],
                overrides=list(overrides),
                track=track,
                shared_ahead=done,
            )
        finally:  # while the API is up: workers deliver their last logs and exit at once
            for a in ahead:
                a.close()
            for cluster in local:
                close_local_cluster(cluster)


def _submit(
    stages: Mapping[str, Stage], branches: Sequence[Branch], services: Services
) -> list[dict[str, Any]]:
    """Submit the shared stages once and every branch's own stages; return their futures.

    Each task carries ``services`` (the store URL and the tracking URI of this process), so
    a worker on another machine uses the same store, whatever its own environment says.
    Each has its estimated critical path as Dask priority: of the tasks a worker could
    start, it starts the one with the longest chain still ahead of it (every branch's
    pretraining before any ILC study), so the sweep does not end on one long chain.
    """
    import dask

    # one estimate for all branches (each reads every stage's history from the store): a
    # priority only orders the tasks, and the registered scenarios change no run size
    seconds = critical_path_seconds(list(stages.values()), branches[0].cfg, default_store())
    shared: dict[str, Any] = {}
    for name in SHARED:
        st = stages[name]
        shared[name] = st.task.submit(
            cfg=branches[0].cfg,
            upstream={u: shared[u] for u in st.spec.upstream},
            services=services,
        )
    out = []
    for b in branches:
        futures: dict[str, Any] = dict(shared)
        for name, st in stages.items():
            if name in SHARED:
                continue
            with dask.annotate(priority=round(1000 * seconds[name])):  # in milliseconds
                futures[name] = st.task.submit(
                    cfg=b.cfg,
                    upstream={u: futures[u] for u in st.spec.upstream},
                    services=services,
                )
        out.append(futures)
    return out


def _drain_dask_workers() -> None:
    """Have every Dask worker deliver its queued Prefect logs before the API goes away."""
    try:
        from prefect.context import FlowRunContext

        ctx = FlowRunContext.get()
        if ctx is not None:  # prefect-dask's client is not Dask's default one
            ctx.task_runner.client.run(drain_prefect_services_async)
    except Exception as err:  # nothing to drain, or the cluster is already closing
        get_run_logger().debug("Dask workers not drained: %s", err)


def _write_outputs(
    out: Path,
    per_seed: pd.DataFrame,
    summary: pd.DataFrame,
    episodes: pd.DataFrame,
    ylabel: str = "tracking MSE",
) -> None:
    (out / "figures").mkdir(parents=True, exist_ok=True)
    per_seed.to_parquet(out / "per_seed.parquet", index=False)
    summary.to_parquet(out / "summary.parquet", index=False)
    for name, fig in episode_figures(episodes, ylabel).items():
        fig.savefig(out / "figures" / f"{name}.png", dpi=110)
    (out / "summary.md").write_text(summary_markdown(summary))


@flow(name="ilcirl-sweep", validate_parameters=True)
def sweep_flow(
    config_path: str,
    scenarios: list[str],
    seeds: list[int],
    overrides: list[str] | None = None,
    track: bool = True,
    shared_ahead: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Run every (scenario, seed) branch of the pipeline and summarize over seeds.

    ``shared_ahead`` records what :class:`SharedAhead` did before the flow started (the
    shared stages' keys, sources and seconds); it goes to ``sweep.json``.

    Writes ``data/sweeps/<key>/summary.parquet`` (median, IQR, min, max per scenario,
    method, metric, window), ``per_seed.parquet``, ``summary.md`` and ``figures/*.png``;
    logs them to one MLflow parent run with a child run per branch.
    """
    logger = get_run_logger()
    t0 = time.perf_counter()
    branches = branch_configs(config_path, scenarios, seeds, overrides or [])
    stages = {st.spec.name: st for st in load_stages()}
    tracker = Tracker() if track else None
    if tracker is not None:
        tracker.check()
    logger.info("sweep: %d branches (%s × seeds %s) on Dask", len(branches), scenarios, seeds)
    services = Services.current()
    futures = _submit(stages, branches, services)
    manifests, sources = [], []
    for b, futs in zip(branches, futures, strict=True):
        manifests.append({n: f.result() for n, f in futs.items()})
        sources.append({n: source_of(f.state) for n, f in futs.items()})
        _log_branch(logger, b, sources[-1])
    _drain_dask_workers()
    from prefect.runtime import flow_run

    return _finish_sweep(
        SweepRecord(config_path, list(scenarios), list(seeds), list(overrides or []), t0),
        branches,
        manifests,
        sources,
        tracker,
        logger,
        flow_run_id=str(flow_run.id),
        shared_ahead=list(shared_ahead or []),
    )


@dataclass(frozen=True)
class SweepRecord:
    """What a sweep was asked for, and when it started (``time.perf_counter``)."""

    config_path: str
    scenarios: list[str]
    seeds: list[int]
    overrides: list[str]
    t0: float


def _log_branch(logger: Any, b: Branch, sources: Mapping[str, str]) -> None:
    done = ", ".join(f"{n} {STATE_NAMES[src]}" for n, src in sources.items())
    logger.info("sweep branch %s seed %d: %s", b.scenario, b.seed, done)


def _finish_sweep(
    asked: SweepRecord,
    branches: Sequence[Branch],
    manifests: Sequence[Mapping[str, Manifest]],
    sources: Sequence[Mapping[str, str]],
    tracker: Tracker | None,
    logger: Any,
    flow_run_id: str,
    shared_ahead: list[dict[str, Any]],
) -> dict[str, Any]:
    """Summarize the branches' stored artifacts over seeds, write the sweep's folder and
    log it to MLflow: the end of a sweep, through Prefect or from the store alone."""
    store = default_store()
    rows, episodes = [], []
    for b, m in zip(branches, manifests, strict=True):
        comp_tables = store.load_tables(m["compare"])
        ilc, online = (store.load_tables(m[n]) for n in ("ilc_study", "online"))
        rows.append(branch_rows(b.scenario, b.seed, comp_tables, ilc, online))
        episodes.append(comp_tables["episodes"].assign(scenario=b.scenario))
    per_seed = pd.concat(rows, ignore_index=True)
    summary = summarize(per_seed)
    key = sweep_key(branches)
    out = get_settings().data_dir / "sweeps" / key
    from ilcirl_core.figures import tracking_label
    from ilcirl_core.plant_registry import build_plant

    ylabel = tracking_label(build_plant(branches[0].cfg.plant))  # the scenarios share the plant
    _write_outputs(out, per_seed, summary, pd.concat(episodes, ignore_index=True), ylabel)
    wall = time.perf_counter() - asked.t0
    states = {
        f"{b.scenario}/seed{b.seed}": {n: STATE_NAMES[src] for n, src in srcs.items()}
        for b, srcs in zip(branches, sources, strict=True)
    }
    facts = {
        "key": key,
        "config_path": asked.config_path,
        "scenarios": asked.scenarios,
        "seeds": asked.seeds,
        "overrides": asked.overrides,
        "wall_s": round(wall, 1),
        "states": states,
        "shared_ahead": shared_ahead,
        "from_store": flow_run_id == NO_FLOW_RUN,
    }
    (out / "sweep.json").write_text(json.dumps(facts, indent=2))
    run_id = None
    if tracker is not None:
        run_id = _log_sweep(
            tracker, branches, manifests, sources, out, summary, wall, key, flow_run_id
        )
    logger.info("sweep done in %.1f s: %s", wall, out)
    return {
        "key": key,
        "output": str(out),
        "mlflow_run_id": run_id,
        "wall_s": wall,
        "from_store": facts["from_store"],
    }


def can_skip_prefect(branches: Sequence[Branch]) -> bool:
    """A sweep needs neither Prefect nor Dask when every stage of every branch is stored
    and :func:`flows.store_run.prefect_unneeded` (the rule of a warm ``ilcirl run``)."""
    return prefect_unneeded() and all_stored(branches)


def all_stored(branches: Sequence[Branch]) -> bool:
    """Whether every stage of every branch is a verified artifact of the store."""
    stages = load_stages()
    store = default_store()
    for b in branches:
        keys = stage_keys(stages, b.cfg)
        if any(store.lookup(st.spec.name, keys[st.spec.name]).status != "hit" for st in stages):
            return False
    return True


def sweep_from_store(asked: SweepRecord, branches: Sequence[Branch], track: bool) -> dict[str, Any]:
    """A sweep whose every stage is in the store, summarized without Prefect or Dask (as a
    warm ``ilcirl run`` is recorded): the same folder, ``sweep.json`` (``from_store``) and
    MLflow runs as :func:`sweep_flow`'s. A stage whose artifact went missing since
    :func:`all_stored` said so is computed here, in this process."""
    stages, store = load_stages(), default_store()
    tracker = Tracker() if track else None
    log.info("sweep: %d branches, every stage in the store (no Prefect, no Dask)", len(branches))
    manifests, sources = [], []
    for b in branches:
        runs = run_in_order(b.cfg, stages, store, progress=False)
        manifests.append({n: r.manifest for n, r in runs.items()})
        sources.append({n: r.source for n, r in runs.items()})
        _log_branch(log, b, sources[-1])
    return _finish_sweep(asked, branches, manifests, sources, tracker, log, NO_FLOW_RUN, [])


def _log_sweep(
    tracker: Tracker,
    branches: Sequence[Branch],
    manifests: Sequence[Mapping[str, Manifest]],
    sources: Sequence[Mapping[str, str]],
    out: Path,
    summary: pd.DataFrame,
    wall: float,
    key: str,
    flow_run_id: str,
) -> str:
    base = branches[0].cfg
    parent = tracker.start_pipeline(
        config=base.model_dump(mode="json"),
        config_hash=base.config_hash(),
        flow_run_id=flow_run_id,
        run_name=f"sweep-{base.name}",
        tags={
            "kind": "sweep",
            "sweep_key": key,
            "scenarios": ",".join(dict.fromkeys(b.scenario for b in branches)),
            "seeds": ",".join(str(s) for s in dict.fromkeys(b.seed for b in branches)),
        },
    )
    store = default_store()
    for b, m, srcs in zip(branches, manifests, sources, strict=True):
        for name in ("ilc_study", "compare"):
            tracker.log_stage(
                parent,
                m[name],
                source=srcs[name],
                store=store,
                config_hash=b.cfg.config_hash(),
                tags={"branch": f"{b.scenario}/seed{b.seed}"},
            )
    sel = summary[summary["window"].isin(["last_100", "final_eval", "converged"])]
    values = {
        f"{r.scenario}/{r.method}/{r.metric}_{r.window}_median": float(r.median)
        for r in sel.itertuples()
    }
    tracker.log_metrics(parent, {**values, "wall_s": wall})
    files = ["summary.parquet", "per_seed.parquet", "summary.md", "sweep.json"]
    tracker.log_files(parent, [out / f for f in files])
    tracker.log_files(parent, sorted((out / "figures").glob("*.png")), "figures")
    tracker.finish(parent)
    return parent
