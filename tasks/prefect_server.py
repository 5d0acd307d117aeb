"""The Prefect API this process uses, serving deployments, and the clean-up of killed runs.

- :func:`prefect_api` makes one Prefect API available to this process and its workers:
  the configured ``PREFECT_API_URL`` (checked first), or a temporary local server that
  dies with this process. On leaving, queued logs and events are delivered before the
  server stops, so nothing is retried against a server that is gone.
- :func:`serve` serves deployments until SIGINT or SIGTERM, and then stops promptly: the
  running flow runs are interrupted (SIGKILL after a grace period), the runner's loops are
  cancelled, and no child process is left.
- :func:`seed_database` starts a fresh data folder's Prefect database as a copy of the
  empty, migrated one this machine keeps (:func:`keep_template`), instead of migrating it.
- :func:`reap_dead_flow_runs` marks flow runs whose process was killed as ``Crashed`` (each
  flow run started through :func:`prefect_api` is tagged with its process's liveness lock).
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import math
import os
import shutil
import signal
import socket
import sqlite3
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from tasks import _locks
from tasks._supervise import Supervised, process_running, stop_children
from tasks.settings import configured_prefect_api, get_settings

log = logging.getLogger("ilcirl.prefect")


class PrefectApiError(RuntimeError):
    """The Prefect API cannot be reached or started."""


# ------------------------------------------------------------------------------ the API
def check_api(url: str, timeout_s: float = 5.0) -> None:
    """Fail now if the Prefect API at ``url`` does not answer ``/health``.

    Raises
    ------
    PrefectApiError
        Naming the URL and what to do.
    """
    try:
        with urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout_s) as resp:
            ok = resp.status == 200
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = getattr(err, "reason", err)
        raise PrefectApiError(
            f"Prefect API PREFECT_API_URL={url!r} cannot be reached ({reason}); start the "
            "server (`prefect server start`), fix the URL, or unset PREFECT_API_URL to use a "
            "temporary local server"
        ) from None
    if not ok:
        raise PrefectApiError(f"Prefect API {url!r}: /health did not answer OK")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_temporary_server(
    timeout_s: float | None = None, while_starting: Callable[[], None] | None = None
) -> tuple[Supervised, str]:
    """Start a local Prefect server that dies with this process; return it and its API URL.

    It is Prefect's own temporary server (the ``create_app`` factory under uvicorn, on
    ``PREFECT_HOME``'s SQLite database, UI off), run in a supervised process group of its
    own instead of as a plain child, so that not even ``kill -9`` of this process leaves
    it listening. ``while_starting()`` is called once the server process is launched,
    while it boots (seconds this process would otherwise wait); if it raises, the server
    is stopped and the error raised.

    Raises
    ------
    PrefectApiError
        If it does not answer ``/health`` within ``timeout_s`` (default
        ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS``).
    """
    from prefect.settings import (
        PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS,
        get_current_settings,
    )

    limit = float(timeout_s or PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value())
    env = {
        **os.environ,
        "PREFECT_UI_ENABLED": "0",
        "PREFECT__SERVER_EPHEMERAL": "1",
        "PREFECT__SERVER_FINAL": "1",
        **get_current_settings().to_environment_variables(exclude_unset=True),
    }
    env.pop("PREFECT_API_URL", None)
    import prefect

    for _ in range(3):  # a port taken between choosing and binding: try another one
        port = _free_port()
        url = f"http://127.0.0.1:{port}/api"
        cmd = [sys.executable, "-m", "uvicorn", "--app-dir", str(prefect.__module_path__.parent)]
        cmd += ["--factory", "prefect.server.api.server:create_app", "--host", "127.0.0.1"]
        cmd += ["--port", str(port), "--log-level", "error", "--lifespan", "on"]
        launched = time.monotonic()
        server = Supervised(cmd, env=env)
        log.info("starting a temporary Prefect server on %s (it stops with this run)", url)
        if while_starting is not None:
            try:
                while_starting()
            except BaseException:
                server.stop()
                raise
            while_starting = None
        end = time.monotonic() + limit
        while time.monotonic() < end and server.running():
            with contextlib.suppress(PrefectApiError):
                check_api(url, timeout_s=2)
                record_start_seconds(time.monotonic() - launched)
                return server, url
            time.sleep(0.2)
        code = server.stop()
        if time.monotonic() >= end:
            raise PrefectApiError(
                f"the temporary Prefect server did not start within {limit:.0f} s"
            )
        log.info("temporary Prefect server exited with code %s; retrying", code)
    raise PrefectApiError("the temporary Prefect server could not be started (3 attempts)")


def _start_seconds_file() -> Path:
    """Where this machine keeps how long its last temporary Prefect server took to start."""
    return get_settings().cache_dir / "prefect-start-seconds.txt"


def record_start_seconds(seconds: float) -> None:
    """Keep the seconds from a temporary server's launch to its first answer (the run
    plan's estimate adds them); a failure to write only loses the number."""
    path = _start_seconds_file()
    part = path.with_name(f"{path.name}.{os.getpid()}.part")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        part.write_text(f"{seconds:.3f}\n")
        os.replace(part, path)
    except OSError as err:
        log.debug("start time of the Prefect server not kept at %s: %s", path, err)
        with contextlib.suppress(OSError):
            part.unlink()


def last_start_seconds() -> float | None:
    """How long the last temporary Prefect server of this machine took to start, if known."""
    try:
        seconds = float(_start_seconds_file().read_text())
    except (OSError, ValueError):
        return None
    return seconds if math.isfinite(seconds) and seconds >= 0 else None


# ------------------------------------------------------- a fresh database, migrated once
def sqlite_database() -> Path | None:
    """The file of Prefect's database when it is the default one, SQLite in
    ``PREFECT_HOME`` (``prefect.db``); ``None`` for a configured database of any kind."""
    from prefect.settings import get_current_settings

    settings = get_current_settings()
    url = settings.server.database.connection_url
    raw = url.get_secret_value() if url is not None else ""
    default = Path(settings.home) / "prefect.db"
    return default if raw == f"sqlite+aiosqlite:///{default}" else None


def empty_database_template() -> Path:
    """Where this machine keeps Prefect's empty, migrated database for this Prefect version
    (its SHA-256 beside it, in ``<name>.sha256``)."""
    import prefect

    return get_settings().cache_dir / f"prefect-{prefect.__version__}-empty.db"


def _is_empty_and_migrated(db: Path) -> bool:
    """An intact SQLite file at one migration revision, with block types and no flow run."""
    try:
        uri = f"{db.resolve().as_uri()}?mode=ro"  # quoted: '#', '%', '?' in a folder name
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as con:
            con.text_factory = bytes  # a damaged schema must not fail on decoding
            ok = con.execute("PRAGMA integrity_check").fetchall() == [(b"ok",)]
            revisions = con.execute("SELECT count(*) FROM alembic_version").fetchone()[0]
            blocks = con.execute("SELECT count(*) FROM block_type").fetchone()[0]
            runs = con.execute("SELECT count(*) FROM flow_run").fetchone()[0]
    except (sqlite3.Error, OSError, ValueError):
        return False
    return bool(ok and revisions == 1 and blocks > 0 and runs == 0)


def _digest_file(path: Path) -> Path:
    """Where the SHA-256 of ``path`` is kept (``<name>.sha256``)."""
    return path.with_name(path.name + ".sha256")


def _template_intact(template: Path) -> bool:
    """The template's bytes match the SHA-256 kept with it, and it is a migrated database."""
    from tasks.artifact import sha256_file

    try:
        kept = _digest_file(template).read_text().strip()
        return kept == sha256_file(template) and _is_empty_and_migrated(template)
    except (OSError, UnicodeDecodeError):
        return False


def remove_dead_partials(folder: Path, name: str, suffix: str) -> list[Path]:
    """Delete the partial copies ``<name>.<pid>.<suffix>`` in ``folder`` whose process is gone.

    The copies of :func:`seed_database` and :func:`keep_template` carry their writer's
    process id; a copy is removed only when that process no longer runs (a ``kill -9``
    mid-copy), so another process's copy in progress is never touched.

    Returns
    -------
    list of Path
        The files removed.
    """
    removed = []
    for path in folder.glob(f"{name}.*.{suffix}"):
        pid = path.name[len(name) + 1 : -len(suffix) - 1]
        if not pid.isdigit() or process_running(int(pid)):
            continue
        with contextlib.suppress(OSError):
            path.unlink()
            removed.append(path)
    return removed


def seed_database(db: Path, template: Path) -> bool:
    """Start a database that does not exist yet as a copy of ``template`` (if it is intact).

    A fresh SQLite database is otherwise built by Prefect's migrations and block
    registration when its server first starts (14 s here against 6 s on a copy,
    ``benchmarks/bench_prefect_start.py``). The
    server still checks the copy's migration revision on start and upgrades it if needed.
    A template whose bytes no longer match its SHA-256 is deleted (the next fresh start
    makes a new one); whatever goes wrong, the server migrates a fresh database instead.

    Returns
    -------
    bool
        Whether ``db`` was created from the template.
    """
    if db.parent.is_dir():  # the copies of runs killed while they copied
        remove_dead_partials(db.parent, db.name, "seed")
    if db.exists() or not template.is_file():
        return False
    part = db.with_name(f"{db.name}.{os.getpid()}.seed")
    try:
        if not _template_intact(template):
            log.info("ignoring the damaged Prefect database template %s", template)
            for path in (template, _digest_file(template)):
                path.unlink(missing_ok=True)
            return False
        db.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, part)
        os.link(part, db)  # never a half-copied database, never over an existing one
    except OSError as err:
        log.info("Prefect database template %s not used: %s", template, err)
        return False
    finally:
        with contextlib.suppress(OSError):
            part.unlink()
    log.info("Prefect database: a copy of the migrated empty one in %s", template.parent)
    return True


def keep_template(db: Path, template: Path) -> None:
    """Snapshot a database its server has just migrated (before any run) as ``template``.

    The copy is taken with SQLite's online backup (consistent while the server runs) into
    a file of its own, checked, its SHA-256 written beside it, then renamed into place;
    any failure only means that the next fresh data folder migrates again.
    """
    from tasks.artifact import sha256_file

    part = template.with_name(f"{template.name}.{os.getpid()}.part")
    try:
        template.parent.mkdir(parents=True, exist_ok=True)
        for suffix in ("part", "part.sha256"):
            remove_dead_partials(template.parent, template.name, suffix)
        with (
            contextlib.closing(sqlite3.connect(db)) as src,
            contextlib.closing(sqlite3.connect(part)) as dst,
        ):
            src.backup(dst)
            dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file (no -wal)
        if _is_empty_and_migrated(part):
            _digest_file(part).write_text(sha256_file(part) + "\n")
            os.replace(_digest_file(part), _digest_file(template))  # another one's: ignored
            os.replace(part, template)
    except (OSError, sqlite3.Error) as err:
        log.debug("no Prefect database template kept at %s: %s", template, err)
    finally:
        for leftover in (part, _digest_file(part)):
            with contextlib.suppress(OSError):
                leftover.unlink()


def _prefect_services() -> tuple[Any, ...]:
    """Prefect's services that queue work for its API: logs and events."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    return (APILogWorker, EventsWorker)


def drain_prefect_services(timeout_s: float = 10.0) -> None:
    """Deliver the logs and events this process still holds for the Prefect API.

    Called before a temporary server stops: otherwise they are retried against a server
    that is gone, for a minute, at interpreter exit. From a running event loop (a Dask
    worker's, through ``client.run``) use :func:`drain_prefect_services_async`.
    """
    for service in _prefect_services():
        with contextlib.suppress(Exception):
            service.drain_all(timeout=timeout_s)


async def drain_prefect_services_async(timeout_s: float = 10.0) -> None:
    """:func:`drain_prefect_services` from a running event loop, where Prefect's drain
    returns an awaitable instead of waiting (left unawaited, nothing waits for the
    delivery and Python warns that the coroutine was never awaited)."""
    for service in _prefect_services():
        with contextlib.suppress(Exception):
            pending = service.drain_all(timeout=timeout_s)
            if inspect.isawaitable(pending):
                await pending


@contextlib.contextmanager
def prefect_api(
    timeout_s: float | None = None, while_starting: Callable[[], None] | None = None
) -> Iterator[str]:
    """One Prefect API for this process and every worker process it starts.

    With ``PREFECT_API_URL`` set, that server is checked and used. Otherwise a temporary
    server is started (one process at a time: a fresh database is migrated on first start,
    or copied from this machine's migrated empty one, :func:`seed_database`) and exported
    as ``PREFECT_API_URL``; it is stopped on leaving, after this process's
    queued logs and events were delivered, and it dies with this process in any case.
    ``while_starting()`` (if given) is called before the API is used: while the temporary
    server boots, or before a configured one is checked.

    Raises
    ------
    PrefectApiError
        If the configured API does not answer, or the temporary server does not start.
    """
    import prefect
    from prefect.settings import PREFECT_API_URL, temporary_settings

    configured = configured_prefect_api()
    if configured:
        if while_starting is not None:
            while_starting()
        check_api(configured)
        try:
            reap_dead_flow_runs()
            with prefect.tags(alive_tag()):
                yield configured
        finally:
            drain_prefect_services()
        return
    with _locks.file_lock(get_settings().locks_dir / "prefect-server.lock", "Prefect start"):
        db, template = sqlite_database(), empty_database_template()
        fresh = db if db is not None and not db.exists() else None
        seeded = fresh is not None and seed_database(fresh, template)
        server, url = start_temporary_server(timeout_s, while_starting)
        if fresh is not None and not seeded:
            keep_template(fresh, template)
    os.environ["PREFECT_API_URL"] = url
    try:
        with temporary_settings({PREFECT_API_URL: url}):
            try:
                reap_dead_flow_runs()
                with prefect.tags(alive_tag()):
                    yield url
            finally:
                drain_prefect_services()
    finally:
        os.environ.pop("PREFECT_API_URL", None)
        server.stop()


def _ctrl_c_reached_the_group() -> bool:
    """Whether this process is in the terminal's foreground group (a Ctrl-C reaches every
    process of it, the flow-run children included)."""
    try:
        return os.tcgetpgrp(sys.stdin.fileno()) == os.getpgrp()
    except (OSError, ValueError, AttributeError):
        return False


def serve(*deployments: Any, grace_s: float = 3.0) -> int:
    """Serve deployments (Prefect's ``Runner``, as ``prefect.serve``) until SIGINT or SIGTERM.

    On the first signal the flow runs this runner started (its child processes) get
    SIGTERM, unless a Ctrl-C in the terminal already reached them (SIGINT); Prefect's
    engine reports the run as crashed and exits, those left after ``grace_s`` are killed.
    Then the runner is stopped (``Runner.astop``, which now has no run to wait for): its
    loops are cancelled and its deployments' schedules paused, as ``prefect.serve`` does.
    Prefect's own SIGTERM path cancels each run through the API and waits for it instead
    (about 10 s with one run in progress), and its SIGINT path leaves a run's state open.
    A second signal exits at once.

    Returns
    -------
    int
        0 after a signal (a requested stop).
    """
    import asyncio

    from prefect.runner import Runner

    runner = Runner(pause_on_shutdown=True)
    for deployment in deployments:
        runner.add_deployment(deployment)
    received: list[int] = []

    def on_signal(signum: int, frame: object = None) -> None:
        if received:  # a second signal: no more waiting
            os._exit(128 + signum)
        received.append(signum)
        name = signal.Signals(signum).name
        log.info("%s received: stopping the flow runs in progress and the runner", name)
        reached = signum == signal.SIGINT and _ctrl_c_reached_the_group()
        killed = stop_children(0 if reached else signal.SIGTERM, grace_s)
        if killed:
            log.warning("killed flow-run process(es) %s after %.0f s", killed, grace_s)
        # not raised from here: a KeyboardInterrupt raised in a signal handler lands in
        # whatever runs at that moment (once, a weakref callback, which swallowed it and
        # the runner served on); the loop below stops the runner instead
        stop.set()

    def stop_runner() -> None:
        runner.stopping = True  # what Runner.handle_sigterm does, with no run left to cancel
        runner.execute_in_background(runner.astop)

    async def serve_until_stopped() -> None:
        started = asyncio.ensure_future(runner.start())
        while not started.done():
            if stop.is_set():
                if runner.started and runner._loop is not None:
                    stop.clear()
                    stop_runner()
                elif not runner.started:  # a signal before the runner is up: cancel it
                    started.cancel()
                    break
            await asyncio.sleep(0.05)
        with contextlib.suppress(asyncio.CancelledError):
            await started

    stop = threading.Event()
    runner.handle_sigterm = on_signal  # type: ignore[method-assign]  # Runner.start installs it
    previous = signal.signal(signal.SIGINT, on_signal)  # before asyncio.run: it keeps ours
    log.info("serving; polling for scheduled runs (Ctrl-C stops)")
    try:
        asyncio.run(serve_until_stopped())
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    log.info("runner stopped")
    return 0


# --------------------------------------------------------------------------- liveness
#: prefix of the flow-run tag naming the liveness lock of the process that runs it
ALIVE_TAG_PREFIX = "ilcirl-alive:"


def alive_tag() -> str:
    """The tag every flow run started here carries: this process's liveness lock."""
    return ALIVE_TAG_PREFIX + _locks.process_alive(get_settings().locks_dir).name


@contextlib.contextmanager
def without_alive_tag() -> Iterator[None]:
    """Inside: task runs created here do not inherit the liveness tag of the flow run.

    Only flow runs need it (:func:`reap_dead_flow_runs` finds a killed run's task runs
    through their flow run), and Prefect asks the server for tag concurrency slots
    before every task run that carries a tag: one more API round trip per task, and one
    that waits behind the server's other writes. Every other tag is kept, so a tag
    concurrency limit a user sets still applies to the stage tasks.
    """
    from prefect.context import TagsContext

    tags = TagsContext.get().current_tags
    kept = {t for t in tags if not t.startswith(ALIVE_TAG_PREFIX)}
    if kept == tags:
        yield
        return
    with TagsContext(current_tags=kept):
        yield


def reap_dead_flow_runs() -> list[str]:
    """Mark ``Crashed`` the flow runs (and their task runs) whose process is gone.

    A flow run started through :func:`prefect_api` carries a tag naming the liveness lock
    of its process; a run still ``RUNNING`` (or ``PENDING``) whose lock is free was killed
    (``kill -9``, OOM, power) and would otherwise stay ``RUNNING`` forever. Runs without
    such a tag, or whose lock file is not here (another machine or data folder), are left
    alone. Returns the ids marked.
    """
    from prefect import get_client
    from prefect.client.schemas import filters as f
    from prefect.client.schemas.objects import StateType
    from prefect.states import Crashed

    locks = get_settings().locks_dir
    running = [StateType.RUNNING, StateType.PENDING]
    marked = []
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(
            flow_run_filter=f.FlowRunFilter(
                state=f.FlowRunFilterState(type=f.FlowRunFilterStateType(any_=running))
            )
        )
        for run in runs:
            names = [t.removeprefix(ALIVE_TAG_PREFIX) for t in run.tags]
            names = [n for n, t in zip(names, run.tags, strict=True) if t != n]
            if not names or _locks.alive(locks / "alive" / names[0]) is not False:
                continue
            message = "its process ended without reporting (killed); marked at the next start"
            tasks = client.read_task_runs(
                task_run_filter=f.TaskRunFilter(
                    flow_run_id=f.TaskRunFilterFlowRunId(any_=[run.id]),
                    state=f.TaskRunFilterState(type=f.TaskRunFilterStateType(any_=running)),
                )
            )
            for task_run in tasks:
                client.set_task_run_state(task_run.id, Crashed(message=message), force=True)
            client.set_flow_run_state(run.id, Crashed(message=message), force=True)
            marked.append(str(run.id))
    if marked:
        log.warning("marked %d Prefect flow run(s) of killed processes as Crashed", len(marked))
    return marked
