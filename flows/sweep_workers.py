"""What a sweep's Dask workers do before their first task: import the stage code.

Kept apart from :mod:`flows.sweep`, with nothing but the standard library imported at the
top: Dask unpickles a function sent to a worker by importing its module there, in the
worker's event loop, and importing :mod:`flows.sweep` (Prefect, pandas) would hold that
loop for a second.
"""

from __future__ import annotations

import threading


def warm_worker() -> int:
    """Import what a stage task imports before the first one arrives: the stage code
    (:func:`tasks._pool.warm_imports`: torch, SB3, CasADi), Prefect's task engine and the
    stage tasks. Returns the process id."""
    import prefect.task_engine  # noqa: F401
    import prefect_dask  # noqa: F401

    from flows.registry import load_stages
    from tasks._pool import warm_imports

    load_stages()
    return warm_imports()


async def warm_in_background() -> None:  # a coroutine: client.run need not wait for it
    """Start :func:`warm_worker` in a background thread of this worker and return."""
    threading.Thread(target=warm_worker, name="ilcirl-warm-imports", daemon=True).start()
