"""What the MLflow runs record beyond their tags: params, files, metrics, dataset inputs.

- :func:`flatten`: a nested config as MLflow params (values cut at MLflow's limit).
- :func:`log_stage_contents` and :func:`log_datasets`: a stage's child run's metrics, params,
  files and dataset inputs (one MLflow dataset per Parquet table, digest from the key).
- :func:`fluent_uri`: MLflow's fluent tracking URI set for a while, for the calls that have
  no client form (model logging, :mod:`tasks.controller_model`).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasks.store import ArtifactStore, Manifest

if TYPE_CHECKING:
    from tasks.objstore import ObjectStore

_PARAM_VALUE_MAX = 6000
#: MLflow's limit on a dataset digest: an artifact key's first 36 hex digits
DIGEST_LENGTH = 36


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested mapping to ``{"a.b.c": "value"}`` strings (MLflow params)."""
    out: dict[str, str] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{name}."))
        else:
            out[name] = str(v)[:_PARAM_VALUE_MAX]
    return out


def dataset_digest(key: str) -> str:
    """The MLflow dataset digest of an artifact key: its first 36 hex digits (MLflow's limit)."""
    return key[:DIGEST_LENGTH]


#: the environment variables MLflow's fluent setters write (and so must be restored)
_FLUENT_ENV = ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI", "MLFLOW_EXPERIMENT_ID")


#: MLflow's fluent state is process-wide; Prefect may run stages in threads
_FLUENT_LOCK = threading.RLock()


@contextlib.contextmanager
def fluent_uri(uri: str, experiment_id: str | None = None) -> Iterator[None]:
    """MLflow's fluent (module-level) tracking and registry URI set to ``uri`` for a while.

    For the few calls that have no client form (``Model.log``, ``pyfunc.load_model``).
    With ``experiment_id``, that experiment is also the active one: ``Model.log`` creates
    its logged model in the active experiment (MLflow's ``Default`` otherwise, whose
    artifact folder is ``./mlruns`` of whatever directory the store was created from).

    On leaving, MLflow's fluent state and the environment variables its setters write
    (``MLFLOW_TRACKING_URI``, ``MLFLOW_REGISTRY_URI``, ``MLFLOW_EXPERIMENT_ID``) are put back
    exactly as they were: restoring with ``set_tracking_uri(get_tracking_uri())`` would pin
    ``MLFLOW_TRACKING_URI`` to MLflow's default (``sqlite:///mlflow.db`` in the working
    directory), and :mod:`tasks.settings` reads that variable. Scopes are serialised by a
    lock, as the state is process-wide.
    """
    import mlflow
    from mlflow.tracking import fluent
    from mlflow.tracking._model_registry import utils as registry_utils
    from mlflow.tracking._tracking_service import utils as tracking_utils

    with _FLUENT_LOCK:
        env = {name: os.environ.get(name) for name in _FLUENT_ENV}
        state = (
            tracking_utils._tracking_uri,
            registry_utils._registry_uri,
            fluent._active_experiment_id,
        )
        try:
            mlflow.set_tracking_uri(uri)
            mlflow.set_registry_uri(uri)
            if experiment_id is not None:  # what set_experiment sets, without a store query
                fluent._active_experiment_id = experiment_id
            yield
        finally:
            mlflow.set_tracking_uri(state[0])  # None: back to "not set" (and resets tracing)
            registry_utils._registry_uri = state[1]
            fluent._active_experiment_id = state[2]
            for name, value in env.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value


def log_files(client: Any, run_id: str, paths: Iterable[Path], folder: str | None = None) -> None:
    """Copy files into a run's artifacts (under ``folder``) with the MLflow ``client``."""
    for path in paths:
        client.log_artifact(run_id, str(path), folder)


def log_stage_scalars(
    client: Any, run_id: str, manifest: Manifest, more: Iterable[Any] = ()
) -> None:
    """Log with ``client`` a stage's scalar metrics (step 0), its compute time and the
    config fields it reads as params, with ``more`` metrics, in one batch."""
    from mlflow.entities import Metric, Param

    now = int(time.time() * 1000)
    metrics = [
        Metric(k, float(v), now, 0) for k, v in manifest.get("metrics", {}).items() if v is not None
    ]
    if "compute_seconds" in manifest:
        metrics.append(Metric("compute_seconds", float(manifest["compute_seconds"]), now, 0))
    params = [Param(k, v) for k, v in flatten(manifest["config"]).items()]
    client.log_batch(run_id, metrics=[*metrics, *more], params=params)


def log_stage_contents(
    client: Any, run_id: str, manifest: Manifest, store: ArtifactStore | ObjectStore, computed: bool
) -> None:
    """Log with ``client`` a stage's metrics (manifest and series), params and files.

    The manifest and the figures always; the Parquet tables and blobs only when the stage was
    ``computed`` in this run.

    Parameters
    ----------
    client
        The MLflow client (``MlflowClient``).
    run_id
        The stage's child run.
    manifest, store
        The stage's artifact and the store holding it.
    computed
        Whether the stage was computed in this run (not taken from the store).
    """
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    series = store.load_series(manifest)
    metrics = [
        Metric(str(m), float(v), now, int(s))
        for s, m, v in series[["step", "metric", "value"]].itertuples(index=False)
    ]
    log_stage_scalars(client, run_id, manifest, metrics)
    client.log_artifact(run_id, str(store.folder(manifest) / "manifest.json"))
    log_files(client, run_id, store.file_paths(manifest, "figures/"), "figures")
    if computed:
        tables = [p for p in store.file_paths(manifest) if p.suffix == ".parquet"]
        log_files(client, run_id, tables, "tables")
        log_files(client, run_id, store.file_paths(manifest, "blobs/"), "blobs")


def log_datasets(
    client: Any,
    run_id: str,
    manifest: Manifest,
    store: ArtifactStore | ObjectStore,
    upstream: Mapping[str, Manifest],
) -> None:
    """Log a stage's tables and its upstream stages' tables as the run's dataset inputs.

    One MLflow dataset per Parquet table: name ``<stage>/<table>``, digest the first 36
    hex digits of the artifact key (:func:`dataset_digest`; MLflow allows no more),
    source the file in the artifact's generation folder, schema and row count from the
    table. Input tags: context (``mlflow.data.context``) the stage that produced the
    table, ``ilcirl.role`` ``produced`` or ``consumed``, ``ilcirl.artifact_key`` the
    whole key.

    Parameters
    ----------
    client
        The MLflow client (``MlflowClient``).
    run_id
        The stage's child run.
    manifest, store
        The stage's artifact and the store holding it (and its upstream artifacts).
    upstream
        The manifests of the stages it consumed.
    """
    import mlflow.data
    from mlflow.entities import DatasetInput, InputTag
    from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

    inputs = []
    parts = [("produced", manifest)] + [("consumed", upstream[u]) for u in sorted(upstream)]
    for role, m in parts:
        where = store.location(m)
        base = where if "://" in where else Path(where).as_uri()
        for name, df in store.load_tables(m).items():
            ds = mlflow.data.from_pandas(
                df,
                source=f"{base}/{name}.parquet",
                name=f"{m['stage']}/{name}",
                digest=dataset_digest(m["key"]),
            )
            tags = [
                InputTag(MLFLOW_DATASET_CONTEXT, m["stage"]),
                InputTag("ilcirl.role", role),
                InputTag("ilcirl.artifact_key", m["key"]),
            ]
            inputs.append(DatasetInput(ds._to_mlflow_entity(), tags=tags))
    if inputs:
        _log_inputs(client, run_id, inputs)


def _log_inputs(client: Any, run_id: str, inputs: list[Any]) -> None:
    """``client.log_inputs``, once more if another process inserted the same dataset
    between MLflow's check and its insert (two runs logging one artifact's tables at the
    same moment): the second time MLflow finds the dataset and only links it."""
    from mlflow.exceptions import MlflowException

    try:
        client.log_inputs(run_id, datasets=inputs)
    except MlflowException as err:
        if "UNIQUE constraint failed" not in str(err):
            raise
        time.sleep(0.2)
        client.log_inputs(run_id, datasets=inputs)
