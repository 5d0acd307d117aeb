"""The stages as Prefect tasks: the task factory and the named states of its results.

- :func:`stage_task` turns a :class:`tasks._stage.StageSpec` into a Prefect task. Prefect
  caches nothing (``NO_CACHE``, no result persistence): the artifact store is the cache,
  verified on every lookup, and the task's named state says where its result came from
  (``Computed``, ``Recomputed``, ``FromStore``; :func:`source_of` reads it back).
- Its artifacts (markdown summary, links, progress): :mod:`tasks.prefect_artifacts`.
- The API, serving deployments and the clean-up of killed runs: :mod:`tasks.prefect_server`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from ilcirl_core.config import ExperimentConfig
from tasks._pool import StagePoolStopped
from tasks._run import run_stage
from tasks._stage import Source, StageSpec, default_store
from tasks.prefect_artifacts import (
    STATE_NAMES,
    ProgressArtifact,
    artifact_key,
    publish_stage_artifacts,
)
from tasks.prefect_server import without_alive_tag
from tasks.settings import Services, get_settings
from tasks.store import ArtifactStore, Manifest
from tasks.store_url import open_store

if TYPE_CHECKING:
    from prefect import Task
    from prefect.states import State

    from tasks.objstore import ObjectStore


_SOURCES: dict[str, Source] = {v: k for k, v in STATE_NAMES.items()}


def source_of(state: State) -> Source:
    """Where a stage task's result came from, read from its state's name."""
    try:
        return _SOURCES[str(state.name)]
    except KeyError:
        raise RuntimeError(f"stage task ended in state {state.name!r}: {state.message}") from None


# ------------------------------------------------------------------------------ the task
def task_options(spec: StageSpec) -> dict[str, Any]:
    """Keyword arguments of ``@task`` for a stage: its name, and no Prefect cache.

    The artifact store is the only cache: a second cache would be one more copy that can
    disagree with the verified store (``docs/decisions.md``, "One cache").
    """
    from prefect.cache_policies import NO_CACHE

    return {
        "name": spec.name,
        "description": spec.description or None,
        "cache_policy": NO_CACHE,
        "persist_result": False,
        "task_run_name": f"{spec.name}-v{spec.version}",
    }


class LazyTask:
    """A stage's Prefect task, built on first use.

    Importing Prefect costs most of a second; ``ilcirl status``, the plan and a run whose
    every stage is in the store never need a task. Attribute access and calls go to the
    real :class:`prefect.Task` (``.fn``, ``.submit``, ``.with_options``, ...).
    """

    def __init__(self, spec: StageSpec) -> None:
        self.spec = spec
        self._task: Task[..., State] | None = None

    @property
    def task(self) -> Task[..., State]:
        """The Prefect task (created, and Prefect imported, on first access)."""
        if self._task is None:
            self._task = _make_task(self.spec)
        return self._task

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        with without_alive_tag():
            return self.task(*args, **kwargs)

    def submit(self, *args: Any, **kwargs: Any) -> Any:
        """``Task.submit``, the task run without the flow run's liveness tag."""
        with without_alive_tag():
            return self.task.submit(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("spec", "_task"):
            raise AttributeError(name)
        return getattr(self.task, name)


def stage_task(spec: StageSpec) -> LazyTask:
    """The Prefect task of a stage: :func:`stage_state` with :func:`task_options`.

    Its result is the stage artifact's manifest. A stage module ends with
    ``run = stage_task(SPEC)``; the task's parameters are ``cfg``, ``upstream`` (the
    upstream manifests by stage name), ``refresh``, ``parent_run_id`` and ``services``
    (the store URL and tracking URI to use, :class:`tasks.settings.Services`; default:
    the settings of the process that runs the task) and ``isolate`` (compute in the
    pipeline's stage pool, :mod:`tasks._pool`). Prefect is imported when the task is
    first used (:class:`LazyTask`).
    """
    return LazyTask(spec)


def _make_task(spec: StageSpec) -> Task[..., State]:
    from prefect import task

    def run(
        cfg: ExperimentConfig,
        upstream: Mapping[str, Manifest] | None = None,
        refresh: bool = False,
        parent_run_id: str | None = None,
        services: Services | None = None,
        isolate: bool = False,
    ) -> State:
        return stage_state(
            spec,
            cfg,
            upstream,
            refresh=refresh,
            parent_run_id=parent_run_id,
            services=services,
            isolate=isolate,
        )

    run.__name__ = run.__qualname__ = spec.name
    run.__doc__ = f"Prefect task of stage ``{spec.name}``: {spec.description}"
    return task(**task_options(spec))(run)


def stage_state(
    spec: StageSpec,
    cfg: ExperimentConfig,
    upstream: Mapping[str, Manifest] | None = None,
    *,
    refresh: bool = False,
    parent_run_id: str | None = None,
    store: ArtifactStore | ObjectStore | None = None,
    services: Services | None = None,
    isolate: bool = False,
) -> State:
    """Body of a stage task: :func:`tasks._run.run_stage`, returned as a named state.

    The state is ``Completed`` with the manifest as its result; its name says what
    happened: ``Computed``, ``Recomputed`` or ``FromStore``. With ``services``, the store
    and the tracking store are those it names, not the worker's own settings.
    """
    from prefect.states import Completed

    tracker = None
    if services is not None:
        store = store or open_store(services.store_url)
        if parent_run_id is not None:
            from tasks.tracking import Tracker

            tracker = Tracker(replace(get_settings(), mlflow_tracking_uri=services.tracking_uri))
    store = store or default_store()
    progress = ProgressArtifact(artifact_key(cfg.name, spec.name, "progress"), spec.name)
    try:
        run = run_stage(
            spec,
            cfg,
            upstream,
            store=store,
            refresh=refresh,
            tracker=tracker,
            parent_run_id=parent_run_id,
            on_progress=progress,
            isolate=isolate,
        )
    except StagePoolStopped as stopped:  # the run is stopping: a state, not a traceback
        from prefect.states import Cancelled

        return Cancelled(message=str(stopped))
    progress.finish()
    publish_stage_artifacts(cfg.name, run.manifest, run.source, store)
    key = run.manifest["key"]
    what = "taken from the artifact store" if run.cache_hit else f"{run.source} and stored"
    return Completed(
        data=run.manifest,
        name=STATE_NAMES[run.source],
        message=f"{spec.name} [{key[:12]}]: {what} ({run.seconds:.1f} s)",
    )
