"""What a sweep's Dask workers do before their first task: import the stage code.

Kept apart from :mod:`flows.sweep`, with nothing but the standard library imported at the
top: Dask unpickles a function sent to a worker by importing its module there, in the
worker's event loop, and importing :mod:`flows.sweep` (Prefect, pandas) would hold that
loop for a second.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Sequence

    from flows.registry import Stage
    from ilcirl_core.config import ExperimentConfig
    from tasks._run import StageRun
    from tasks.objstore import ObjectStore
    from tasks.store import ArtifactStore


def warm_worker() -> int:
    """Import what a stage task imports before the first one arrives: Prefect's task
    engine and the stage tasks (:func:`warm_task_modules`), then the stage code
    (:func:`tasks._pool.warm_imports`: torch, SB3, CasADi). Returns the process id."""
    from tasks._pool import warm_imports

    warm_task_modules()
    return warm_imports()


def warm_task_modules() -> None:
    """Import what unpickling a stage task imports: Prefect's task engine, ``prefect-dask``
    and the stage tasks (light: their heavy imports wait for their compute)."""
    import prefect.task_engine  # noqa: F401
    import prefect_dask  # noqa: F401

    from flows.registry import load_stages

    load_stages()


async def warm_in_background() -> None:  # a coroutine: client.run need not wait for it
    """Warm this worker up: :func:`warm_task_modules` here, in the worker's event loop,
    then torch, SB3 and CasADi (:func:`tasks._pool.warm_imports`) in a background thread.

    The loop is held on purpose for that second: it unpickles each task that arrives,
    which imports Prefect and the stage tasks, and two threads importing the same
    modules at once can hand one of them a partially initialized module (Prefect's
    circular imports did: "cannot import name 'SettingsContext' from partially
    initialized module 'prefect.context'"). A task arriving meanwhile waits in the
    loop's queue. The thread imports only what no unpickling needs.
    """
    from tasks._pool import warm_imports

    warm_task_modules()
    threading.Thread(target=warm_imports, name="ilcirl-warm-imports", daemon=True).start()


def compute_shared(
    cfg: ExperimentConfig, store_url: str, names: tuple[str, ...]
) -> list[dict[str, object]]:
    """Find or compute the stages ``names`` (in order, each after its upstream) for
    ``cfg`` in the store at ``store_url``, outside Prefect (no API needed yet).

    Returns one ``{"stage", "key", "source", "seconds"}`` per stage. The sweep runs it on
    its first worker while the Prefect server boots; the flow's tasks of these stages then
    find them in the store (the store's per-key lock makes a task that arrives earlier
    wait for this computation instead of repeating it).
    """
    from flows.registry import load_stages
    from tasks.store_url import open_store

    runs = run_in_order(cfg, load_stages(names), open_store(store_url))
    return [
        {"stage": n, "key": str(r.manifest["key"]), "source": r.source, "seconds": r.seconds}
        for n, r in runs.items()
    ]


def run_in_order(
    cfg: ExperimentConfig,
    stages: Sequence[Stage],
    store: ArtifactStore | ObjectStore,
    progress: bool = True,
) -> dict[str, StageRun]:
    """Find or compute ``stages`` for ``cfg`` (in order, each after its upstream, which
    must be among them) outside Prefect; each stage's run by name."""
    from tasks._run import run_stage

    runs: dict[str, StageRun] = {}
    for stage in stages:
        spec = stage.spec
        up = {u: runs[u].manifest for u in spec.upstream}
        runs[spec.name] = run_stage(spec, cfg, up, store=store, progress=progress)
    return runs
