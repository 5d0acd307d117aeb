"""Test-session state isolation and the shared Prefect harness.

Every state path of the pipeline (artifact store, Prefect home and result storage, MLflow
store) is pointed at one temporary folder *here, at import, before any test module imports
Prefect or MLflow*: ``prefect_test_harness`` isolates only Prefect's database, not result
storage, so without this a cached result of a developer's real run (or of the previous
test session) would leak into the tests.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

SESSION_DATA = Path(tempfile.mkdtemp(prefix="ilcirl-test-")) / "data"
os.environ["ILCIRL_DATA_DIR"] = str(SESSION_DATA)
for _var in (
    "ILCIRL_ARTIFACT_ROOT",
    "ILCIRL_STORE_URL",
    "ILCIRL_PREFECT_HOME",
    "ILCIRL_PREFECT_RESULTS",
    "ILCIRL_MLFLOW_ARTIFACTS",
    "ILCIRL_EXPERIMENT",
    "ILCIRL_MLFLOW_UI",
    "MLFLOW_TRACKING_URI",
    "MLFLOW_RUN_ID",
    "PREFECT_API_URL",
    "PREFECT_TASKS_REFRESH_CACHE",
):
    os.environ.pop(_var, None)
os.environ["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"] = "120"
# in-process flow runs compute one stage after the other (no stage processes to spawn);
# the side-by-side path is tested on its own (tests/test_flow.py, tests/test_processes.py)
os.environ["ILCIRL_WORKERS"] = "1"

from tasks.settings import apply_prefect_env  # noqa: E402  (must follow the env set-up)

apply_prefect_env()
atexit.register(shutil.rmtree, SESSION_DATA.parent, True)

REPO = Path(__file__).resolve().parent.parent
QUICK = REPO / "configs" / "quick.yaml"


@pytest.fixture(scope="session")
def prefect_harness() -> Iterator[None]:
    """One temporary Prefect server for the whole session (flow tests only, ~7 s)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


#: the environment variables MLflow's fluent API writes
MLFLOW_ENV = ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI", "MLFLOW_EXPERIMENT_ID")

#: small run sizes for the one quick pipeline run shared by the MLflow and Prefect tests
QUICK_SMALL = ["online.episodes=2", "ilc.batches=2", "pretrain.episodes=1"]


@pytest.fixture(scope="session")
def quick_run(prefect_harness: None, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One pipeline run of ``configs/quick.yaml`` (small sizes) on stores of its own.

    The environment points at those stores only while the pipeline runs; the tests read
    them through the returned ``settings`` (``result`` is the flow's return value). It runs
    from an empty working directory of its own (``cwd``; what the run left there is
    ``cwd_after``), and ``env_after`` holds the MLflow variables as the run left them.
    """
    from flows.pipeline import pipeline
    from tasks.settings import get_settings

    root = tmp_path_factory.mktemp("quick-run")
    cwd = tmp_path_factory.mktemp("quick-run-cwd")
    uri = f"sqlite:///{root}/mlflow.db"
    mp = pytest.MonkeyPatch()
    mp.setenv("ILCIRL_ARTIFACT_ROOT", str(root / "artifacts"))
    mp.setenv("MLFLOW_TRACKING_URI", uri)
    mp.setenv("ILCIRL_MLFLOW_ARTIFACTS", str(root / "mlruns"))
    mp.chdir(cwd)
    try:
        result = pipeline(config_path=str(QUICK), overrides=QUICK_SMALL)
        settings = get_settings()
        env_after = {k: os.environ.get(k) for k in MLFLOW_ENV}
    finally:
        mp.undo()
    return {
        "result": result,
        "settings": settings,
        "overrides": QUICK_SMALL,
        "uri": uri,
        "cwd": cwd,
        "cwd_after": sorted(p.name for p in cwd.iterdir()),
        "env_after": env_after,
    }


#: test files that take minutes, longest first: handed to the two test processes before
#: the others (``-n 2 --dist loadgroup`` gives out the groups in collection order), so neither
#: process starts one of them while the other is about to finish
HEAVY_FIRST = (
    "test_fault_injection.py",
    "test_cluster.py",
    "test_ui_browser.py",
    "test_prefect_artifacts.py",
    "test_flow.py",
    "test_sweep.py",
    "test_processes.py",
)


#: test files that share the session fixture :func:`quick_run`: one test process runs them
#: all, so the pipeline run behind it is computed once, not once in each process
SHARE_QUICK_RUN = ("test_prefect_artifacts.py", "test_mlflow_model.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Collect the heavy files first (in the order of :data:`HEAVY_FIRST`), the rest after
    them in their usual order; within a file the order is unchanged.

    Each test is also put in an ``xdist_group`` (``--dist loadgroup`` hands a group to one
    test process): its file, so that module fixtures start their servers once, and one
    group for the files of :data:`SHARE_QUICK_RUN`.
    """
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    for item in items:
        name = item.path.name
        group = "quick_run" if name in SHARE_QUICK_RUN else name
        item.add_marker(pytest.mark.xdist_group(group))
