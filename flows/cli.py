"""``ilcirl``: run the pipeline, inspect its store, schedule it, browse it in MLflow.

Commands (``ilcirl <command> --help`` for each)::

    ilcirl run    --config configs/quick.yaml [--set ilc.batches=20] [--only S] [--refresh S]
                  [--until S]
    ilcirl status --config configs/quick.yaml [--set ...]
    ilcirl serve  --config configs/paper.yaml --cron "0 2 * * *"   (needs `prefect server start`)
    ilcirl ui     [--port 5000]                                    (MLflow UI on 127.0.0.1)
    ilcirl explore --config configs/paper.yaml     (stage 5 per exploration.log_stds value)
    ilcirl report RUN                  (HTML report of a run id or config, from the store)
    ilcirl sweep  --config configs/paper.yaml --seeds 0 1 2 --scenarios paper mismatch
                  [--workers 2 | --address tcp://host:8786]
    ilcirl diff   OTHER_DATA_DIR [--stage S]   (the stored artifacts against another store's)

State goes under the repository's ``data/`` (see ``tasks/settings.py`` for the environment
variables that move it); the commands work from any working directory. Every run checks
the config and the environment first, prints its plan (stages taken from the store, stages
to compute, estimated time), and only then starts Prefect.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from flows.cli_parser import DEFAULT_CRON, UsageError, build_parser
from flows.registry import EXPLORATION, PIPELINE, STAGES
from tasks.settings import LOG_FORMAT

if TYPE_CHECKING:
    from ilcirl_core.config import ExperimentConfig

log = logging.getLogger("ilcirl")

__all__ = ["build_deployment", "build_parser", "main"]


# ------------------------------------------------------------------------------ helpers
def cron_schedule(cron: str, timezone: str | None = None) -> Any:
    """Prefect's ``Cron`` schedule of ``cron`` in ``timezone`` (UTC if None).

    Raises
    ------
    UsageError
        If ``cron`` is not a cron expression or ``timezone`` not an IANA timezone name.
    """
    import zoneinfo

    from prefect.schedules import Cron

    if timezone is not None:
        try:
            zoneinfo.ZoneInfo(timezone)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError, OSError):  # OSError: a folder
            raise UsageError(
                f"--timezone {timezone!r} is not an IANA timezone name (e.g. 'UTC', "
                "'Europe/Berlin', 'America/New_York')"
            ) from None
    try:
        return Cron(cron, timezone=timezone) if timezone else Cron(cron)
    except Exception as err:
        raise UsageError(f"--cron {cron!r} is not a valid cron expression: {err}") from None


def build_deployment(
    config: str | Path,
    overrides: Sequence[str] = (),
    cron: str = DEFAULT_CRON,
    name: str = "scheduled",
    timezone: str | None = None,
) -> Any:
    """The pipeline as a Prefect ``RunnerDeployment`` on a cron schedule (not yet served).

    Parameters
    ----------
    config
        Config file; stored absolute in the deployment's parameters.
    overrides
        Dotted overrides passed to every scheduled run.
    cron
        Cron expression (UTC unless ``timezone``).
    name
        Deployment name.
    timezone
        IANA timezone of the cron.

    Raises
    ------
    UsageError
        If ``cron`` or ``timezone`` is not valid (:func:`cron_schedule`).
    """
    from flows.pipeline import pipeline
    from flows.registry import resolve_config_path
    from ilcirl_core.config import load_config

    path = resolve_config_path(config)
    load_config(path, list(overrides))
    schedule = cron_schedule(cron, timezone)
    return pipeline.to_deployment(
        name=name,
        schedules=[schedule],
        parameters={"config_path": str(path), "overrides": list(overrides)},
        tags=["ilcirl"],
        description=f"ilcirl pipeline on {path.name}, cron {cron!r}",
    )


def _print_stage_rows(stages: dict[str, dict[str, str]]) -> None:
    print(f"{'stage':<12}{'state':<12}{'key':<15}")
    for name, row in stages.items():
        print(f"{name:<12}{row['state']:<12}{row['key'][:12]:<15}")


def _print_where(result: dict[str, Any], t0: float) -> None:
    """Where the run's record is: the parent run, and its MLflow page when a UI is known."""
    from tasks.tracking import Tracker, run_url

    tracker = Tracker()
    run_id = result["parent_run_id"]
    print(f"MLflow parent run {run_id}  ({tracker.uri})")
    if tracker.ui_address:
        print(f"  {run_url(tracker.ui_address, result['experiment_id'], run_id)}")
    else:
        print("  browse it with `ilcirl ui` (it prints the address of the runs table)")
    if result.get("report"):
        print(f"run report {result['report']}")
    print(f"wall time {time.perf_counter() - t0:.1f} s")


# ----------------------------------------------------------------------------- commands
def _run_flow(
    args: argparse.Namespace,
    names: Sequence[str],
    then: Callable[[dict[str, Any]], None] | None = None,
    **flags: str | None,
) -> int:
    """``run`` and ``explore``: check, print the plan, then run the pipeline flow (and
    ``then(result)`` before the record's address)."""
    from flows.preflight import preflight, print_plan
    from flows.registry import check_upstream_stored, load_stages, plan, preview, upstream_map
    from flows.store_run import can_skip_prefect, run_from_store
    from tasks._stage import default_store
    from tasks.tracking import Tracker

    t0 = time.perf_counter()
    path, cfg = preflight(args.config, args.overrides, track=False)
    stages = load_stages(names)
    actions = plan(list(names), **flags, upstream=upstream_map(stages))
    rows = preview(stages, cfg, actions, default_store())
    if any(r.computes for r in rows):
        _check_plant(cfg)  # a plant its builder cannot make fails here, before the plan
    print_plan(stages, cfg, actions, rows)
    check_upstream_stored(stages, rows, default_store())
    if can_skip_prefect(rows):
        print("  (no temporary Prefect server: nothing runs; the record goes to MLflow)")
        Tracker().check()
        result = run_from_store(str(path), list(args.overrides), stages, actions)
    else:
        from tasks.prefect_server import prefect_api

        def while_prefect_starts() -> None:  # seconds the server's boot would cost anyway
            Tracker().check()  # an unusable tracking store stops the run here
            _prestart_stage_pool(stages, rows)
            import flows.pipeline  # noqa: F401

        with prefect_api(while_starting=while_prefect_starts):
            from flows.pipeline import pipeline

            result = pipeline(
                config_path=str(path),
                overrides=list(args.overrides),
                stage_names=list(names),
                **flags,
            )
    print(f"\nconfig {cfg.name!r} ({path}), hash {result['config_hash']}")
    _print_stage_rows(result["stages"])
    if then is not None:
        then(result)
    _print_where(result, t0)
    return 0


def _print_exploration(result: dict[str, Any]) -> None:
    """The exploration study's errors per initial log-std, from its stored table."""
    from tasks._stage import default_store

    row = result["stages"].get("exploration")
    store = default_store()
    found = store.lookup("exploration", row["key"]) if row else None
    if found is None or found.manifest is None:
        return
    study = store.load_tables(found.manifest)["study"]
    print("\nexploration: tracking MSE per initial log-std (mean over seeds)")
    print(f"{'log_std_init':>12}  {'training, last 100':>18}  {'agent alone, end':>16}  seeds")
    for _, r in study.iterrows():
        print(
            f"{r['log_std_init']:>12.2f}  {r['train_mse_tracked_last_100']:>18.4f}  "
            f"{r['eval_agent_alone_mse_tracked_end']:>16.4f}  {int(r['n_seeds'])}"
        )


def _prestart_stage_pool(stages: Sequence[Any], rows: Sequence[Any]) -> None:
    """Start the stage processes while Prefect's server starts, if stages will run side by
    side (the flow takes them; :func:`tasks._pool.prestart`)."""
    from flows.registry import upstream_map
    from tasks._pool import prestart, side_by_side

    computing = [r.name for r in rows if r.computes]
    _, workers = side_by_side(computing, upstream_map(stages))
    if workers > 1:
        prestart(workers)


def cmd_run(args: argparse.Namespace) -> int:
    """``ilcirl run``: validate, plan, start Prefect, run the flow, summarise."""
    return _run_flow(args, PIPELINE, only=args.only, refresh=args.refresh, until=args.until)


def cmd_explore(args: argparse.Namespace) -> int:
    """``ilcirl explore``: the exploration study through Prefect."""
    return _run_flow(args, EXPLORATION, _print_exploration, refresh=args.refresh)


def cmd_status(args: argparse.Namespace) -> int:
    """``ilcirl status``: per stage, key, store state and estimate, and what a run would
    take (as its plan says); runs nothing."""
    from flows.preflight import estimate_lines
    from flows.registry import format_duration, load_stages, plan, preview, resolve_config_path
    from ilcirl_core.config import load_config
    from tasks._stage import default_store

    path = resolve_config_path(args.config)
    cfg = load_config(path, list(args.overrides))
    stages = load_stages()
    store = default_store()
    rows = preview(stages, cfg, plan(PIPELINE), store)
    print(f"config {cfg.name!r} ({path}), hash {cfg.config_hash()}; store {store.root}")
    print(f"{'stage':<12}{'key':<15}{'artifact':<10}{'created':<27}rows / estimate")
    for r in rows:
        found = store.lookup(r.name, r.key)
        state = {"hit": "stored"}.get(found.status, found.status)
        created, detail = "", f"{format_duration(r.seconds)} to compute ({r.basis})"
        if found.manifest is not None:
            m = found.manifest
            created = m["created_at"]
            detail = ", ".join(f"{t}={m['files'][f'{t}.parquet']['rows']}" for t in m["tables"])
        print(f"{r.name:<12}{r.key[:12]:<15}{state:<10}{created:<27}{detail}")
        if found.status == "corrupt":
            print(f"{'':<12}corrupt: {found.reason} (the next run recomputes it)")
    lines = estimate_lines(stages, rows)
    if lines:
        _check_plant(cfg)  # the run would stop on a plant its builder cannot make: say so
        print("a run of this config now:")
        print("\n".join(lines))
    return 0


def _check_plant(cfg: ExperimentConfig) -> None:
    """Check the config against its built plant (a ``ConfigError`` stops the command), and
    warn of the fields a plant of the user's own leaves at the batch reactor's values."""
    from ilcirl_core.stages import check_plant, reactor_unit_defaults

    check_plant(cfg)
    unset = reactor_unit_defaults(cfg)
    if unset:
        print(
            f"warning: plant kind {cfg.plant.kind!r} is a plant of your own, but the config "
            f"leaves {', '.join(unset)} at their defaults, the batch reactor's values in its "
            "units (K, L/s, K², (mol/L)²): set them in your plant's units (docs/own_plant.md, "
            '"The config")'
        )


def cmd_serve(args: argparse.Namespace) -> int:
    """``ilcirl serve``: build the cron deployment and serve it against a Prefect server."""
    cron_schedule(args.cron, args.timezone)  # a bad schedule is named before anything else
    if not os.environ.get("PREFECT_API_URL"):
        print(
            "ilcirl serve needs a running Prefect server (the temporary one cannot schedule):\n"
            "  terminal 1:  prefect server start\n"
            "  terminal 2:  PREFECT_API_URL=http://127.0.0.1:4200/api ilcirl serve --cron ...",
            file=sys.stderr,
        )
        return 2
    from flows.preflight import preflight

    preflight(args.config, args.overrides)
    from tasks.prefect_server import prefect_api, serve

    deployment = build_deployment(args.config, args.overrides, args.cron, args.name, args.timezone)
    print(f"serving deployment {args.name!r} with cron {args.cron!r} (Ctrl-C stops)")
    with prefect_api():
        code = serve(deployment)
    args.served = True  # main exits at once (_exit_now): the runner stopped on a signal
    return code


def cmd_ui(args: argparse.Namespace) -> int:
    """``ilcirl ui``: ``mlflow ui`` on the embedded store, bound to 127.0.0.1."""
    if not 1 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be a TCP port, 1-65535")
    if not 1 <= args.workers <= 64:
        raise UsageError(f"--workers {args.workers}: must be a number of processes, 1-64")
    from tasks.tracking import Tracker, experiment_url

    tracker = Tracker()
    if tracker.uri.startswith(("http://", "https://")):
        tracker.check()
        print(f"MLflow is a server here: {experiment_url(tracker.uri, tracker.experiment_id())}")
        return 0
    from flows.ui import port_in_use, serve_ui

    if port_in_use(args.port):
        raise UsageError(
            f"--port {args.port}: 127.0.0.1:{args.port} is in use (another `ilcirl ui`, "
            "MLflow server or program); give another port with --port"
        )
    tracker.check()
    return serve_ui(args.port, args.open, args.workers)


def cmd_report(args: argparse.Namespace) -> int:
    """``ilcirl report RUN``: the HTML report from stored artifacts (nothing recomputed)."""
    from flows.report import build_report, names_a_config

    if (args.run is None) == (args.config is None):
        raise UsageError(
            "give a pipeline run id or a config, as RUN or as --config, not both"
            if args.run
            else "give a pipeline run id (or prefix), or a config (RUN or --config)"
        )
    if args.config is not None:  # as the other commands resolve it (a missing file: said)
        from flows.registry import resolve_config_path

        args.run = str(resolve_config_path(args.config))
    if args.overrides and not names_a_config(args.run):
        raise UsageError(
            f"--set applies to a config file; {args.run!r} is taken as a pipeline run id, "
            "whose report shows the values it ran with"
        )
    page = build_report(args.run, list(args.overrides), args.out)
    print(f"report written: {page}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """``ilcirl sweep``: seeds x scenarios through Prefect on Dask, summarized over seeds."""
    from flows.preflight import preflight
    from flows.sweep import check_remote, run_sweep
    from flows.sweep_grid import branch_configs

    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be at least 1")
    branch_configs(args.config, args.scenarios, args.seeds, list(args.overrides))  # the grid
    if args.address:  # before anything is checked or started
        check_remote(args.address, track=not args.no_track)
    t0 = time.perf_counter()
    preflight(args.config, args.overrides, track=not args.no_track)
    res = run_sweep(
        args.config,
        args.scenarios,
        args.seeds,
        list(args.overrides),
        address=args.address,
        workers=args.workers,
        track=not args.no_track,
    )
    print(f"sweep {res['key']}: {res['output']} (summary.md, summary.parquet, figures/)")
    if res["mlflow_run_id"]:
        print(f"MLflow sweep run {res['mlflow_run_id']}")
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    return 0


def _other_store(text: str) -> Any:
    """The store ``ilcirl diff`` compares with: a data folder's, a folder's or a URL's."""
    from tasks.store_url import open_store

    if "://" in text:
        return open_store(text)
    folder = Path(text).expanduser()
    if not folder.is_dir():
        raise UsageError(
            f"diff {text!r}: no such folder; give a data folder, an artifact "
            "folder or an s3:// store URL"
        )
    return open_store(folder / "artifacts" if (folder / "artifacts").is_dir() else folder)


def cmd_diff(args: argparse.Namespace) -> int:
    """``ilcirl diff OTHER``: this store's artifacts against another's, key by key."""
    from tasks._stage import default_store
    from tasks.store_diff import diff_stores

    other = _other_store(args.other)
    store = default_store()
    stages = args.stages or list(STAGES)
    res = diff_stores(store, other, stages)
    print(f"this store {store.root}, other {getattr(other, 'root', args.other)}")
    for d in res.compared:
        print(f"{d.stage:<12}{d.key[:12]:<15}{d.verdict}")
        for line in d.differences:
            print(f"{'':<27}{line}")
    for where, keys in (("this store", res.only_a), ("the other", res.only_b)):
        if keys:
            print(f"only in {where}: " + ", ".join(f"{s} {k[:12]}" for s, k in keys))
    for line in res.unreadable:
        print(f"unreadable: {line}")
    counts = {
        v: sum(d.verdict == v for d in res.compared)
        for v in ("identical", "timing only", "different")
    }
    print(f"{len(res.compared)} shared keys: " + ", ".join(f"{n} {v}" for v, n in counts.items()))
    if not res.compared:
        print("no key in both stores: their configs, code versions or upstream artifacts differ")
        return 1
    return 0 if res.same else 1


COMMANDS = {
    "run": cmd_run,
    "status": cmd_status,
    "serve": cmd_serve,
    "ui": cmd_ui,
    "report": cmd_report,
    "sweep": cmd_sweep,
    "explore": cmd_explore,
    "diff": cmd_diff,
}


def expected_errors() -> tuple[type[BaseException], ...]:
    """Errors reported in one line, no traceback: the user's or the environment's (exit
    code 2), and a damaged artifact a reader could not use (the last one; exit code 1)."""
    from flows.registry import PipelineError
    from flows.report import ReportError
    from flows.sweep_grid import SweepError
    from ilcirl_core.config import ConfigError
    from tasks.prefect_server import PrefectApiError
    from tasks.s3 import StoreUrlError
    from tasks.store import CorruptArtifactError, StoreWriteError
    from tasks.tracking import TrackingError

    return (
        ConfigError,
        UsageError,
        PipelineError,
        ReportError,
        SweepError,
        TrackingError,
        PrefectApiError,
        StoreUrlError,
        StoreWriteError,
        CorruptArtifactError,
    )


class _NoTracebackFor(logging.Filter):
    """Drop the traceback of an expected error from Prefect's log lines (the line stays)."""

    def __init__(self, errors: tuple[type[BaseException], ...]) -> None:
        super().__init__()
        self.errors = errors

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], self.errors):
            record.exc_info, record.exc_text = None, None
        return True


def _exit_now(code: int) -> None:
    """Exit without the interpreter's teardown of torch, MLflow, Prefect... (2-5 s on a busy
    machine): for ``serve`` after a signal, once the runner has stopped and queued logs were
    delivered (not when it refused to start). Exit handlers still run and the streams are
    flushed."""
    import atexit

    atexit._run_exitfuncs()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ilcirl`` console script; returns the exit code."""
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    for noisy in ("httpx", "httpcore", "alembic", "urllib3"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    # MLflow's bar for every artifact it reads back (a run's config, a report's figures)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    args = build_parser().parse_args(argv)
    errors = expected_errors()
    for name in ("prefect.flow_runs", "prefect.task_runs"):
        logging.getLogger(name).addFilter(_NoTracebackFor(errors))
    try:
        code = COMMANDS[args.command](args)
        if getattr(args, "served", False):
            _exit_now(code)
        return code
    except KeyboardInterrupt:
        computes = args.command in ("run", "explore", "sweep")
        left = " (what was stored stays in the store; the next run computes the rest)"
        print(f"ilcirl {args.command}: interrupted{left if computes else ''}", file=sys.stderr)
        return 130
    except errors as err:
        print(f"ilcirl {args.command}: {err}", file=sys.stderr)
        return 1 if isinstance(err, errors[-1]) else 2
    except Exception as err:
        traceback.print_exc()
        print(f"ilcirl {args.command} failed: {type(err).__name__}: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
