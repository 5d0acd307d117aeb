"""The pipeline flow: the stages of :data:`PIPELINE`, in order, for one config.

Wiring only. Each name in :data:`PIPELINE` is a module ``tasks/<name>.py`` that defines
``SPEC`` (a :class:`tasks._stage.StageSpec`) and ``run`` (its Prefect task); a stage's
upstream manifests are handed to it by name, as its spec declares. Adding a stage is one
new file in ``tasks/`` and one line in :data:`PIPELINE`.

Per pipeline run: one MLflow parent run (config hash, git commit, Prefect flow-run id), one
child run per stage that ran or came from cache, and a log line per stage saying which.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from prefect import flow
from prefect.logging import get_run_logger
from prefect.tasks import Task

from ilcirl_core.config import ExperimentConfig, load_config
from tasks._stage import StageSpec, default_store, stage_key
from tasks.settings import get_settings
from tasks.store import Manifest
from tasks.tracking import Tracker

#: the stages in run order; each is tasks/<name>.py defining SPEC and the task ``run``
PIPELINE: tuple[str, ...] = (
    "rto",
    "ltv",
    "ilc_study",
    "pretrain",
    "online",
    "baseline",
    "compare",
)

Action = Literal["run", "refresh", "skip"]


class PipelineError(RuntimeError):
    """The pipeline cannot run as asked (unknown stage, missing upstream artifact...)."""


@dataclass(frozen=True)
class Stage:
    """One pipeline stage: its spec and its Prefect task."""

    spec: StageSpec
    task: Task[..., Any]


def load_stages(names: Sequence[str] = PIPELINE) -> list[Stage]:
    """Import ``tasks/<name>.py`` for each name and check the wiring.

    Raises
    ------
    PipelineError
        If a module lacks ``SPEC``/``run``, its spec has another name, or a stage's
        upstream does not come earlier in ``names``.
    """
    stages: list[Stage] = []
    seen: set[str] = set()
    for name in names:
        module = importlib.import_module(f"tasks.{name}")
        spec, task = getattr(module, "SPEC", None), getattr(module, "run", None)
        if not isinstance(spec, StageSpec) or not isinstance(task, Task):
            raise PipelineError(f"tasks/{name}.py must define SPEC (a StageSpec) and a task `run`")
        if spec.name != name:
            raise PipelineError(f"tasks/{name}.py defines SPEC.name={spec.name!r}")
        late = [u for u in spec.upstream if u not in seen]
        if late:
            raise PipelineError(f"stage {name} needs {late}, which must come earlier in PIPELINE")
        seen.add(name)
        stages.append(Stage(spec, task))
    return stages


def plan(
    names: Sequence[str],
    only: str | None = None,
    refresh: str | None = None,
    until: str | None = None,
) -> dict[str, Action]:
    """What each stage does: ``run`` (cache allowed), ``refresh`` (recompute) or ``skip``.

    ``only`` runs that one stage (the others are looked up, never computed); ``refresh``
    recomputes that stage and every stage after it; ``until`` stops after that stage (the
    later ones are skipped).

    Raises
    ------
    PipelineError
        If ``only``, ``refresh`` or ``until`` is not a stage name.
    """
    for flag, value in (("--only", only), ("--refresh", refresh), ("--until", until)):
        if value is not None and value not in names:
            raise PipelineError(f"{flag} {value!r} is not a stage; stages are {list(names)}")
    first_refresh = names.index(refresh) if refresh is not None else len(names)
    last = names.index(until) if until is not None else len(names) - 1
    actions: dict[str, Action] = {}
    for i, name in enumerate(names):
        if (only is not None and name != only) or i > last:
            actions[name] = "skip"
        else:
            actions[name] = "refresh" if i >= first_refresh else "run"
    return actions


def stage_keys(stages: Sequence[Stage], cfg: ExperimentConfig) -> dict[str, str]:
    """Every stage's key for ``cfg``: keys follow from the config alone, nothing runs."""
    keys: dict[str, str] = {}
    for st in stages:
        keys[st.spec.name] = stage_key(st.spec, cfg, {u: keys[u] for u in st.spec.upstream})
    return keys


def resolve_config_path(config_path: str | Path) -> Path:
    """``config_path`` as given if it exists, else relative to the repository root."""
    p = Path(config_path).expanduser()
    if not p.is_absolute() and not p.exists():
        candidate = get_settings().repo_root / p
        if candidate.exists():
            return candidate.resolve()
    return p.resolve()


@flow(name="ilcirl-pipeline", validate_parameters=True)
def pipeline(
    config_path: str = "configs/quick.yaml",
    overrides: list[str] | None = None,
    only: str | None = None,
    refresh: str | None = None,
    until: str | None = None,
    stage_names: list[str] | None = None,
) -> dict[str, Any]:
    """Run the pipeline's stages for one config (cached stages are read, not recomputed).

    Parameters
    ----------
    config_path
        YAML config, absolute or relative to the working directory or the repository.
    overrides
        Dotted ``section.field=value`` overrides.
    only
        Run only this stage (its upstream artifacts must be in the store).
    refresh
        Recompute this stage and all stages after it.
    until
        Stop after this stage.
    stage_names
        Another stage list than :data:`PIPELINE` (e.g. the exploration study's).

    Returns
    -------
    dict
        ``parent_run_id``, ``config_hash`` and per stage ``key``, ``state`` and ``source``.
    """
    from prefect.runtime import flow_run

    logger = get_run_logger()
    cfg = load_config(resolve_config_path(config_path), list(overrides or []))
    stages = load_stages(tuple(stage_names) if stage_names else PIPELINE)
    actions = plan([s.spec.name for s in stages], only, refresh, until)
    keys = stage_keys(stages, cfg)
    store = default_store()
    tracker = Tracker()
    tracker.check()
    logger.info(
        "pipeline for config %r (hash %s): %s",
        cfg.name,
        cfg.config_hash(),
        ", ".join(f"{n}={a}" for n, a in actions.items()),
    )
    parent = tracker.start_pipeline(
        config=cfg.model_dump(mode="json"),
        config_hash=cfg.config_hash(),
        flow_run_id=flow_run.id,
        run_name=f"pipeline-{cfg.name}",
        tags={"config_name": cfg.name, "config_path": str(config_path)},
    )
    manifests: dict[str, Manifest | None] = {}
    report: dict[str, dict[str, str]] = {}
    try:
        for st in stages:
            name = st.spec.name
            action = actions[name]
            if action == "skip":
                found = store.lookup(name, keys[name])
                manifests[name] = found.manifest
                report[name] = {"key": keys[name], "state": "Skipped", "source": found.status}
                continue
            missing = [u for u in st.spec.upstream if manifests.get(u) is None]
            if missing:
                raise PipelineError(
                    f"stage {name} needs the artifacts of {missing}, which are not in the store "
                    f"for this config; run the pipeline without --only first"
                )
            task = st.task.with_options(refresh_cache=True) if action == "refresh" else st.task
            state = task(
                cfg=cfg,
                upstream={u: manifests[u] for u in st.spec.upstream},
                refresh=action == "refresh",
                parent_run_id=parent,
                return_state=True,
            )
            manifest = state.result()
            source = {"Computed": "computed", "Recomputed": "recomputed"}.get(
                str(state.name), "store" if state.name == "FromStore" else "prefect"
            )
            if source == "prefect":
                # Prefect's own cache hit: the task body did not run, so log the child here
                logger.info("%s [%s]: cache hit (Prefect cache record)", name, keys[name][:12])
                tracker.log_stage(
                    parent, manifest, source="prefect", store=store, config_hash=cfg.config_hash()
                )
            manifests[name] = manifest
            report[name] = {"key": manifest["key"], "state": str(state.name), "source": source}
    except BaseException:
        tracker.finish(parent, "FAILED")
        raise
    ran = [n for n, r in report.items() if r["source"] in ("computed", "recomputed")]
    try:  # the run report: built from the stored artifacts, logged with the parent run
        from flows.report import build_report

        page = build_report(parent)
        tracker.client.log_artifact(parent, str(page))
        logger.info("run report: %s", page)
    except Exception as err:  # a report problem must not fail a finished pipeline
        logger.warning("run report not written: %s: %s", type(err).__name__, err)
    tracker.finish(
        parent,
        "FINISHED",
        tags={"stages_computed": ",".join(ran) or "none", "stages": ",".join(report)},
    )
    logger.info("pipeline done: computed %s", ran or "nothing (all from cache)")
    return {"parent_run_id": parent, "config_hash": cfg.config_hash(), "stages": report}
