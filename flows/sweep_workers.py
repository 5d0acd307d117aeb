"""What a sweep's Dask workers do before their first task: import the stage code.

Kept apart from :mod:`flows.sweep`, with nothing but the standard library imported at the
top: Dask unpickles a function sent to a worker by importing its module there, in the
worker's event loop, and importing :mod:`flows.sweep` (Prefect, pandas) would hold that
loop for a second.
"""

from __future__ import annotations

import logging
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
    engine, ``prefect-dask`` and the stage tasks, then the stage code
    (:func:`tasks._pool.warm_imports`: torch, SB3, CasADi). Returns the process id."""
    import prefect.task_engine  # noqa: F401
    import prefect_dask  # noqa: F401

    from flows.registry import load_stages
    from tasks._pool import warm_imports

    load_stages()
    return warm_imports()


async def warm_in_loop() -> None:  # a coroutine: client.run need not wait for it
    """Run :func:`warm_worker` here, in the worker's event loop, holding it (a few seconds)
    on purpose.

    The loop unpickles every task that arrives, which imports Prefect and the stage tasks,
    and a task imports the stage code when it runs: with the imports in a thread of their
    own, two threads imported the same modules at once, and one got a partially
    initialized module (Prefect's circular imports did: "cannot import name
    'SettingsContext' from partially initialized module 'prefect.context'"; torch is
    known to fail the same way). Holding the loop, nothing else of this worker imports
    meanwhile: no task arrives (they wait in the scheduler's queue or go to another
    worker), and the worker is warmed only while it runs none. A failure is only logged:
    the tasks then import what they need themselves.
    """
    try:
        warm_worker()
    except Exception as err:
        logging.getLogger("ilcirl.sweep").warning("a worker's warm-up imports failed: %s", err)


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
