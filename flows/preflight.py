"""Everything checked before a run computes anything, and the plan.

A bad config value, an unwritable folder, or a ``PREFECT_API_URL`` that does not answer
each end the command with one line naming the cause, in seconds, before any server
starts. Then the plan says which stages will be taken from the store and which will
compute, with an estimate of their time from each stage's cost model, so that a
three-hour run is announced as one. The tracking store is checked last (``ilcirl run``
does it while the temporary Prefect server boots, and stops the server if it fails): an
unreachable or damaged one ends the command with one line too, before any compute.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Sequence
from pathlib import Path

from flows.registry import (
    Action,
    PlanRow,
    Stage,
    format_duration,
    preview,
    resolve_config_path,
    upstream_map,
)
from ilcirl_core.config import ExperimentConfig, load_config
from tasks._run import progress_mode
from tasks._stage import default_store
from tasks._work import seed_workers
from tasks.prefect_server import check_api, last_start_seconds
from tasks.settings import configured_prefect_api, get_settings
from tasks.store import StoreWriteError
from tasks.tracking import Tracker


def _check_folder(folder: Path, what: str, variable: str) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise StoreWriteError(
            f"{what} {folder} is not writable ({err.strerror or err}); fix its permissions "
            f"or point {variable} elsewhere"
        ) from None


def preflight(
    config: str, overrides: Sequence[str], track: bool = True
) -> tuple[Path, ExperimentConfig]:
    """Validate the config and the environment; return the config's path and the config.

    Raises
    ------
    ConfigError
        A config value, ``ILCIRL_WORKERS`` or ``ILCIRL_PROGRESS`` is invalid (names the
        field, the value and what is allowed).
    StoreWriteError
        The artifact store, Prefect's home or the lock folder cannot be written.
    TrackingError
        The MLflow store cannot be reached, or its SQLite file is damaged.
    PrefectApiError
        ``PREFECT_API_URL`` is set but does not answer.
    """
    path = resolve_config_path(config)
    cfg = load_config(path, list(overrides))
    seed_workers(cfg)  # ILCIRL_WORKERS is valid
    progress_mode()  # so is ILCIRL_PROGRESS
    s = get_settings()
    default_store().check_writable()
    _check_folder(s.prefect_home, "Prefect home", "ILCIRL_PREFECT_HOME")
    _check_folder(s.locks_dir, "lock folder", "ILCIRL_DATA_DIR")
    url = configured_prefect_api()
    if url:
        check_api(url)
    if track:
        Tracker().check()
    default_store().clean()
    return path, cfg


def _start_line() -> str | None:
    """The plan's line for the temporary Prefect server a computing run starts (None with a
    configured ``PREFECT_API_URL``): as long as its last start on this machine took."""
    if configured_prefect_api():
        return None
    seconds = last_start_seconds()
    if seconds is None:
        return "  and the start of Prefect's temporary server (not timed on this machine yet)"
    return (
        f"  and {format_duration(seconds)} to start Prefect's temporary server (its last start "
        "on this machine)"
    )


def estimate_lines(stages: Sequence[Stage], rows: Sequence[PlanRow]) -> list[str]:
    """The lines that add up a plan's stages to compute: their computation one after the
    other, side by side in the run's processes (when more than one), and the temporary
    Prefect server's start; none when nothing is to compute."""
    computing = [r for r in rows if r.computes]
    if not computing:
        return []
    total = sum(r.seconds for r in computing)
    top = max(computing, key=lambda r: r.seconds)
    lines = [
        f"  {len(computing)} stage(s) to compute: {format_duration(total)} of computation "
        f"one after the other (longest: {top.name}, {format_duration(top.seconds)})"
    ]
    from tasks._pool import estimated_wall, side_by_side

    names, upstream = [r.name for r in computing], upstream_map(stages)
    _, workers = side_by_side(names, upstream)
    if workers > 1:
        wall = estimated_wall(names, upstream, {r.name: r.seconds for r in computing}, workers)
        lines.append(f"  {format_duration(wall)} side by side in {workers} processes")
    start = _start_line()
    if start is not None:
        lines.append(start)
    return lines


def print_plan(
    stages: Sequence[Stage],
    cfg: ExperimentConfig,
    actions: dict[str, Action],
    rows: list[PlanRow] | None = None,
) -> list[PlanRow]:
    """Print what each stage will do and the estimated compute time; return the plan
    (``rows``, when :func:`flows.registry.preview` has made it already)."""
    rows = preview(stages, cfg, actions, default_store()) if rows is None else rows
    print(f"plan for config {cfg.name!r} (hash {cfg.config_hash()}):")
    for r in rows:
        when = f"{format_duration(r.seconds)}  ({r.basis})" if r.outcome != "store" else ""
        if r.outcome == "skip":
            when = ""
        print(f"  {r.name:<12}{r.outcome:<10}{r.key[:12]:<14}{when}".rstrip())
    lines = estimate_lines(stages, rows)
    for line in lines:
        print(line)
    if not lines:
        stored = sum(r.outcome == "store" for r in rows)
        skipped = len(rows) - stored
        if skipped:
            print(f"  nothing to compute: {stored} stage(s) from the store, {skipped} skipped")
        else:
            print("  nothing to compute: every stage is taken from the store")
    return rows
