"""A run whose every stage is in the store, recorded without Prefect.

When the plan finds every stage of a run in the store (verified) and no Prefect server is
configured (``PREFECT_API_URL`` unset), ``ilcirl run`` does not start the temporary Prefect
server: that server stops when the run ends, so nobody browses the flow run it would
record, and starting it is most of a warm run's time. The MLflow record is the one a flow run
leaves: one parent run, one child run per stage (linked to the run that computed its
artifact), the run report. With ``PREFECT_API_URL`` set, or flow runs of a killed process
waiting to be marked crashed, the flow runs as always.
"""

from __future__ import annotations

import logging
import sqlite3
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from flows.registry import Action, Stage, resolve_config_path, stage_keys
from ilcirl_core.config import ExperimentConfig, load_config
from tasks._run import run_stage
from tasks._stage import default_store
from tasks.prefect_artifacts import STATE_NAMES
from tasks.store import Manifest
from tasks.tracking import Tracker

log = logging.getLogger("ilcirl.pipeline")

#: the parent run's tag ``prefect_flow_run_id`` of a run recorded without Prefect
NO_FLOW_RUN = "none (every stage from the store, no Prefect server)"


def start_parent(
    tracker: Tracker,
    cfg: ExperimentConfig,
    config_path: str,
    flow_run_id: object,
    stages: Sequence[Stage] = (),
) -> str:
    """The pipeline's MLflow parent run (config, hash, git commit, Prefect flow run), named
    and tagged ``study`` as the exploration study or the pipeline, as ``stages`` make it."""
    study = "exploration" if any(st.spec.name == "exploration" for st in stages) else "pipeline"
    return tracker.start_pipeline(
        config=cfg.model_dump(mode="json"),
        config_hash=cfg.config_hash(),
        flow_run_id=str(flow_run_id),
        run_name=f"{study}-{cfg.name}",
        tags={"config_name": cfg.name, "config_path": str(config_path), "study": study},
    )


def write_report(
    tracker: Tracker,
    parent: str,
    logger: logging.Logger | logging.LoggerAdapter[logging.Logger],
    publish: Callable[[Path], None] | None = None,
) -> Path | None:
    """The run report, from the stored artifacts, logged with the parent run (and handed
    to ``publish``, e.g. a Prefect link artifact); its path, ``None`` if it could not be
    written. A report problem is a warning: it must not fail a finished pipeline."""
    try:
        from flows.report import build_report

        page = build_report(parent)
        tracker.client.log_artifact(parent, str(page))
        if publish is not None:
            publish(page)
        logger.info("run report: %s", page)
        return page
    except Exception as err:
        logger.warning("run report not written: %s: %s", type(err).__name__, err)
        return None


def finish_pipeline(
    tracker: Tracker,
    parent: str,
    cfg: ExperimentConfig,
    report: Mapping[str, Mapping[str, str]],
    logger: logging.Logger | logging.LoggerAdapter[logging.Logger],
    publish: Callable[[Path], None] | None = None,
) -> dict[str, Any]:
    """Write the run report, close the parent run and return the run's summary (parent
    run, experiment, config hash, each stage's key, state and source, the report's path
    or ``None``)."""
    ran = [n for n, r in report.items() if r["source"] in ("computed", "recomputed")]
    page = write_report(tracker, parent, logger, publish)
    tracker.finish(
        parent,
        "FINISHED",
        tags={"stages_computed": ",".join(ran) or "none", "stages": ",".join(report)},
    )
    logger.info("pipeline done: computed %s", ran or "nothing (all from the store)")
    return {
        "parent_run_id": parent,
        "experiment_id": tracker.experiment_id(),
        "config_hash": cfg.config_hash(),
        "stages": dict(report),
        "report": None if page is None else str(page),
    }


def all_from_store(plan_rows: Sequence[Any]) -> bool:
    """Whether a plan (:func:`flows.registry.preview` rows) computes nothing."""
    return all(r.outcome in ("store", "skip") for r in plan_rows)


def flow_runs_marked_running(prefect_home: Path) -> bool:
    """Whether the temporary server's database holds flow runs marked running or pending.

    Those may belong to a killed process, and only a run that starts the server marks them
    crashed (:func:`tasks.prefect_server.reap_dead_flow_runs`): a warm run then goes
    through Prefect. Read-only; an unreadable database counts as yes.
    """
    db = prefect_home / "prefect.db"
    if not db.is_file():
        return False
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as conn:
            (n,) = conn.execute(
                "SELECT count(*) FROM flow_run WHERE state_type IN ('RUNNING', 'PENDING')"
            ).fetchone()
    except sqlite3.Error:
        return True
    return bool(n)


def prefect_unneeded() -> bool:
    """Whether work that computes nothing may go without Prefect: no Prefect server is
    configured, and no flow run of the temporary server's database waits to be marked
    crashed."""
    from tasks.settings import configured_prefect_api, get_settings

    return not configured_prefect_api() and not flow_runs_marked_running(
        get_settings().prefect_home
    )


def can_skip_prefect(plan_rows: Sequence[Any]) -> bool:
    """A run needs no Prefect when it computes nothing and :func:`prefect_unneeded`."""
    return all_from_store(plan_rows) and prefect_unneeded()


def run_from_store(
    config_path: str,
    overrides: Sequence[str],
    stages: Sequence[Stage],
    actions: Mapping[str, Action],
) -> dict[str, Any]:
    """Record a run whose every stage is in the store; the result has the shape of
    :func:`flows.pipeline.pipeline`'s.

    A stage whose artifact went missing or corrupt since the plan was made is computed
    here, as the flow would (the lookup is repeated under the stage's lock).
    """
    cfg = load_config(resolve_config_path(config_path), list(overrides))
    keys = stage_keys(stages, cfg)
    store, tracker = default_store(), Tracker()
    parent = start_parent(tracker, cfg, config_path, NO_FLOW_RUN, stages)
    manifests: dict[str, Manifest] = {}
    report: dict[str, dict[str, str]] = {}
    try:
        for st in stages:
            name = st.spec.name
            if actions[name] == "skip":
                found = store.lookup(name, keys[name])
                if found.manifest is not None:
                    manifests[name] = found.manifest
                report[name] = {"key": keys[name], "state": "Skipped", "source": found.status}
                continue
            up = {u: manifests[u] for u in st.spec.upstream}
            run = run_stage(st.spec, cfg, up, store=store, tracker=tracker, parent_run_id=parent)
            manifests[name] = run.manifest
            state = STATE_NAMES[run.source]
            report[name] = {"key": run.manifest["key"], "state": state, "source": run.source}
    except BaseException:
        tracker.finish(parent, "FAILED")
        raise
    return finish_pipeline(tracker, parent, cfg, report, log)
