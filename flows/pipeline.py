"""The pipeline flow: the stages of a stage list (by default the main pipeline).

Wiring only: the stages come from :mod:`flows.registry`, and a stage's upstream manifests
are handed to it by name, as its spec declares. With ``ILCIRL_WORKERS`` above 1 (default:
the machine's cores) the stages that do not depend on each other compute side by side, in
the processes of a stage pool (:mod:`tasks._pool`); otherwise one after the other. Per
pipeline run: one MLflow parent run (config hash, git commit, Prefect flow-run id), one
child run per stage that ran or was taken from the store, a log line per stage saying
which, and the HTML run report.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from prefect import flow
from prefect.logging import get_run_logger

from flows.registry import (
    PIPELINE,
    Action,
    PipelineError,
    Stage,
    critical_path_seconds,
    load_stages,
    missing_upstream_error,
    plan,
    resolve_config_path,
    stage_keys,
    upstream_map,
)
from flows.store_run import finish_pipeline, start_parent
from ilcirl_core.config import ExperimentConfig, load_config
from tasks._pool import side_by_side, stage_pool
from tasks._prefect import source_of
from tasks._stage import default_store
from tasks.prefect_artifacts import publish_report_link
from tasks.store import ArtifactStore, Manifest
from tasks.tracking import Tracker

__all__ = ["PIPELINE", "PipelineError", "pipeline"]


def _run_one_stage(
    st: Stage,
    action: Action,
    key: str,
    cfg: ExperimentConfig,
    manifests: Mapping[str, Manifest | None],
    parent: str,
    store: ArtifactStore,
) -> tuple[Manifest | None, dict[str, str]]:
    """Run, refresh or skip one stage; return its manifest and its row of the summary."""
    name = st.spec.name
    if action == "skip":
        found = store.lookup(name, key)
        return found.manifest, {"key": key, "state": "Skipped", "source": found.status}
    _check_upstream(st, manifests)
    state = st.task(
        cfg=cfg,
        upstream={u: manifests[u] for u in st.spec.upstream},
        refresh=action == "refresh",
        parent_run_id=parent,
        return_state=True,
    )
    manifest = state.result()
    row = {"key": manifest["key"], "state": str(state.name), "source": source_of(state)}
    return manifest, row


#: the plan's actions as the flow's log says them (``run`` takes a stored artifact if any)
_ACTION_WORDS: dict[str, str] = {
    "run": "from the store or computed",
    "refresh": "recomputed",
    "skip": "skipped",
}


def _check_upstream(st: Stage, have: Mapping[str, object]) -> None:
    missing = [u for u in st.spec.upstream if have.get(u) is None]
    if missing:  # an artifact gone since the plan was checked
        raise missing_upstream_error(st.spec.name, missing)


def _side_by_side(
    stages: Sequence[Stage],
    actions: Mapping[str, Action],
    keys: Mapping[str, str],
    store: ArtifactStore,
) -> tuple[set[str], int]:
    """The stages to compute that can run beside another, and the processes to use
    (:func:`tasks._pool.side_by_side`)."""
    computing = [
        st.spec.name
        for st in stages
        if actions[st.spec.name] == "refresh"
        or (
            actions[st.spec.name] == "run"
            and store.lookup(st.spec.name, keys[st.spec.name]).status != "hit"
        )
    ]
    return side_by_side(computing, upstream_map(stages))


def _run_side_by_side(
    stages: Sequence[Stage],
    actions: Mapping[str, Action],
    keys: Mapping[str, str],
    cfg: ExperimentConfig,
    manifests: dict[str, Manifest | None],
    report: dict[str, dict[str, str]],
    parent: str,
    side: set[str],
) -> None:
    """Submit every stage as a Prefect task, each as soon as its upstream is done; the
    stages of ``side`` compute in the stage pool. Waits for all of them, so a failure of
    one leaves the others' artifacts stored; then raises the first failure in run order."""
    from prefect.futures import wait

    store = default_store()
    futures: dict[str, Any] = {}
    for st in stages:
        name = st.spec.name
        if actions[name] == "skip":
            found = store.lookup(name, keys[name])
            manifests[name] = found.manifest
            report[name] = {"key": keys[name], "state": "Skipped", "source": found.status}
            continue
        have = {**manifests, **futures}
        _check_upstream(st, have)
        futures[name] = st.task.submit(
            cfg=cfg,
            upstream={u: have[u] for u in st.spec.upstream},
            refresh=actions[name] == "refresh",
            parent_run_id=parent,
            isolate=name in side,
        )
    wait(list(futures.values()))
    for name, fut in futures.items():
        manifest = fut.result()
        manifests[name] = manifest
        state = fut.state
        report[name] = {
            "key": manifest["key"],
            "state": str(state.name),
            "source": source_of(state),
        }


@flow(name="ilcirl-pipeline", validate_parameters=True)
def pipeline(  # long: its docstring; the flow is one sequence of stages
    config_path: str = "configs/quick.yaml",
    overrides: list[str] | None = None,
    only: str | None = None,
    refresh: str | None = None,
    until: str | None = None,
    stage_names: list[str] | None = None,
) -> dict[str, Any]:
    """Run the stages for one config (stages in the store are read, not recomputed).

    Parameters
    ----------
    config_path
        YAML config, absolute or relative to the working directory or the repository.
    overrides
        Dotted ``section.field=value`` overrides.
    only
        Run only this stage (its upstream artifacts must be in the store).
    refresh
        Recompute this stage and every stage that depends on it.
    until
        Stop after this stage.
    stage_names
        Another stage list than :data:`flows.registry.PIPELINE` (e.g. the exploration
        study's).

    Returns
    -------
    dict
        ``parent_run_id``, ``config_hash`` and per stage ``key``, ``state`` and ``source``.
    """
    from prefect.runtime import flow_run

    logger = get_run_logger()
    cfg = load_config(resolve_config_path(config_path), list(overrides or []))
    stages = load_stages(tuple(stage_names) if stage_names else PIPELINE)
    actions = plan(
        [s.spec.name for s in stages], only, refresh, until, upstream=upstream_map(stages)
    )
    keys = stage_keys(stages, cfg)
    store = default_store()
    tracker = Tracker()
    tracker.check()
    plan_text = ", ".join(f"{n}: {_ACTION_WORDS[a]}" for n, a in actions.items())
    logger.info("pipeline for config %r (hash %s): %s", cfg.name, cfg.config_hash(), plan_text)
    parent = start_parent(tracker, cfg, config_path, flow_run.id, stages)
    manifests: dict[str, Manifest | None] = {}
    report: dict[str, dict[str, str]] = {}
    side, workers = _side_by_side(stages, actions, keys, store)
    try:
        if workers > 1:
            logger.info(
                "computing %s side by side in %d processes",
                [n for n in actions if n in side],  # in the pipeline's order
                workers,
            )
            with stage_pool(workers) as pool:
                pool.priorities = critical_path_seconds(stages, cfg, store, side)
                try:
                    _run_side_by_side(stages, actions, keys, cfg, manifests, report, parent, side)
                except BaseException:
                    pool.finish_logging(raise_errors=False)  # the stage's error is the news
                    raise
                pool.finish_logging()  # the child runs are complete before the report
        else:
            for st in stages:
                name = st.spec.name
                manifests[name], report[name] = _run_one_stage(
                    st, actions[name], keys[name], cfg, manifests, parent, store
                )
    except BaseException:
        tracker.finish(parent, "FAILED")
        raise
    publish = lambda page: publish_report_link(cfg.name, page)  # noqa: E731
    return finish_pipeline(tracker, parent, cfg, report, logger, publish)
