"""MLflow tracking: one parent run per pipeline run, one child run per stage.

Everything goes through :class:`mlflow.tracking.MlflowClient` with explicit run ids: the
fluent API's active run is thread-local (and Prefect may run tasks in worker threads), so
children name their parent explicitly (tag ``mlflow.parentRunId``). Metrics, params and
tags are sent with ``log_batch`` in chunks, never one call per value.

Embedded by default (SQLite + artifact folder under ``data/``, see :mod:`tasks.settings`);
``MLFLOW_TRACKING_URI=http://host:port`` switches to a server. :meth:`Tracker.check` is
called before any compute and fails with a clear :class:`TrackingError` when the store
cannot be reached.
"""

from __future__ import annotations

import logging
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from tasks.settings import Settings, get_settings
from tasks.store import ArtifactStore, Manifest, file_lock

log = logging.getLogger("ilcirl.tracking")

#: MLflow's per-request limits of ``log_batch``
MAX_METRICS, MAX_PARAMS, MAX_TAGS = 1000, 100, 100
_PARAM_VALUE_MAX = 6000


class TrackingError(RuntimeError):
    """The MLflow tracking store cannot be reached or initialised."""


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


def git_commit(repo: Path) -> str:
    """``HEAD`` of the checkout at ``repo`` (``+dirty`` if tracked files changed) or ``unknown``."""
    try:
        sha = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{sha}+dirty" if dirty else sha


def _chunks(items: list[Any], size: int) -> Iterable[list[Any]]:
    for i in range(0, len(items), size):
        yield items[i : i + size]


class Tracker:
    """MLflow client bound to the project's tracking store and experiment.

    Parameters
    ----------
    settings
        Where the store is; default :func:`tasks.settings.get_settings`.
    """

    def __init__(self, settings: Settings | None = None) -> None:
        self.settings = settings or get_settings()
        self.uri = self.settings.mlflow_tracking_uri
        self._client: Any = None
        self._experiment_id: str | None = None

    @property
    def client(self) -> Any:
        """The :class:`mlflow.tracking.MlflowClient` (imported lazily: mlflow is slow to import)."""
        if self._client is None:
            from mlflow.tracking import MlflowClient

            self._client = MlflowClient(tracking_uri=self.uri)
        return self._client

    # ------------------------------------------------------------------------ reachability
    def check(self, timeout_s: float = 5.0) -> str:
        """Fail fast if the tracking store is unusable; return the experiment id.

        For ``http(s)`` URIs the server's ``/health`` endpoint must answer within
        ``timeout_s``; for the embedded SQLite store its folder must be writable. Then the
        experiment is created if needed (under a file lock, so two processes starting on a
        fresh store do not race the schema migration).

        Raises
        ------
        TrackingError
            With the URI, the cause and what to do about it.
        """
        if self.uri.startswith(("http://", "https://")):
            url = self.uri.rstrip("/") + "/health"
            try:
                with urllib.request.urlopen(url, timeout=timeout_s) as resp:
                    ok = resp.status == 200
            except (urllib.error.URLError, OSError) as err:
                raise TrackingError(
                    f"MLflow tracking server MLFLOW_TRACKING_URI={self.uri!r} cannot be reached "
                    f"({err}). Start it, fix the URI, or unset MLFLOW_TRACKING_URI to use the "
                    f"embedded store under {self.settings.data_dir}."
                ) from None
            if not ok:
                raise TrackingError(f"MLflow tracking server {self.uri!r}: /health is not OK")
        elif self.uri.startswith("sqlite:///"):
            db = Path(self.uri.removeprefix("sqlite:///"))
            try:
                db.parent.mkdir(parents=True, exist_ok=True)
                probe = db.parent / f".write-probe-{time.time_ns()}"
                probe.touch()
                probe.unlink()
            except OSError as err:
                raise TrackingError(
                    f"MLflow store {self.uri!r}: folder {db.parent} is not writable ({err})"
                ) from None
        return self.experiment_id()

    def experiment_id(self) -> str:
        """Id of the project's experiment, created (with its artifact location) if absent."""
        if self._experiment_id is not None:
            return self._experiment_id
        name = self.settings.experiment
        try:
            with file_lock(self.settings.locks_dir / "mlflow-init.lock", "MLflow store setup"):
                exp = self.client.get_experiment_by_name(name)
                if exp is None:
                    exp_id = self.client.create_experiment(
                        name, artifact_location=self.settings.mlflow_artifact_location
                    )
                else:
                    exp_id = exp.experiment_id
        except TrackingError:
            raise
        except Exception as err:
            raise TrackingError(f"MLflow store {self.uri!r} is not usable: {err}") from err
        self._experiment_id = str(exp_id)
        return self._experiment_id

    # ------------------------------------------------------------------------------- runs
    def start_pipeline(
        self,
        *,
        config: Mapping[str, Any],
        config_hash: str,
        flow_run_id: str | None,
        run_name: str,
        tags: Mapping[str, str] | None = None,
    ) -> str:
        """Open the parent run of one pipeline invocation; return its run id."""
        from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

        all_tags = {
            MLFLOW_RUN_NAME: run_name,
            "config_hash": config_hash,
            "git_commit": git_commit(self.settings.repo_root),
            "prefect_flow_run_id": str(flow_run_id or "none"),
            "kind": "pipeline",
            **dict(tags or {}),
        }
        run = self.client.create_run(self.experiment_id(), tags=all_tags, run_name=run_name)
        run_id = run.info.run_id
        self._log_batch(run_id, params=flatten(config))
        self.client.log_dict(run_id, dict(config), "config.json")
        return run_id

    def finish(
        self, run_id: str, status: str = "FINISHED", tags: Mapping[str, str] | None = None
    ) -> None:
        """Close a run (``FINISHED`` or ``FAILED``), optionally adding tags first."""
        if tags:
            self._log_batch(run_id, tags=dict(tags))
        self.client.set_terminated(run_id, status=status)

    def log_stage(
        self,
        parent_run_id: str,
        manifest: Manifest,
        *,
        source: str,
        store: ArtifactStore,
        config_hash: str | None = None,
    ) -> str:
        """Record one stage as a child run of ``parent_run_id``; return the child's run id.

        Params are the config fields the stage reads; metrics the manifest's scalars (step
        0) and the series table (``step=`` per batch/episode); artifacts the manifest and the
        figures, plus the Parquet tables and blobs when the stage was computed in this run
        (a cache hit points at the artifact folder instead of copying it again).

        Parameters
        ----------
        parent_run_id
            The pipeline run.
        manifest
            The stage's artifact manifest.
        source
            ``computed``, ``recomputed``, ``store`` (artifact store hit) or ``prefect``
            (Prefect cache hit); anything but the first two is tagged ``cache_hit=true``.
        store
            The store holding the artifact.
        config_hash
            Hash of the whole config, repeated on the child for searching.
        """
        from mlflow.entities import Metric
        from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

        stage, key = manifest["stage"], manifest["key"]
        computed = source in ("computed", "recomputed")
        folder = store.path(stage, key)
        tags = {
            MLFLOW_PARENT_RUN_ID: parent_run_id,
            MLFLOW_RUN_NAME: stage,
            "kind": "stage",
            "stage": stage,
            "stage_version": str(manifest["version"]),
            "artifact_key": key,
            "artifact_path": str(folder),
            "cache_hit": "false" if computed else "true",
            "cache_source": source,
            "upstream_keys": ",".join(f"{k}={v}" for k, v in manifest["upstream"].items()),
        }
        if config_hash:
            tags["config_hash"] = config_hash
        run = self.client.create_run(self.experiment_id(), tags=tags, run_name=stage)
        run_id = run.info.run_id
        try:
            now = int(time.time() * 1000)
            metrics = [
                Metric(k, float(v), now, 0)
                for k, v in manifest.get("metrics", {}).items()
                if v is not None
            ]
            series = store.load_series(manifest)
            metrics += [
                Metric(str(m), float(v), now, int(s))
                for s, m, v in series[["step", "metric", "value"]].itertuples(index=False)
            ]
            if "compute_seconds" in manifest:
                metrics.append(
                    Metric("compute_seconds", float(manifest["compute_seconds"]), now, 0)
                )
            self._log_batch(run_id, params=flatten(manifest["config"]), metrics=metrics)
            self.client.log_artifact(run_id, str(folder / "manifest.json"))
            for path in store.file_paths(manifest, "figures/"):
                self.client.log_artifact(run_id, str(path), "figures")
            if computed:
                for path in store.file_paths(manifest):
                    if path.suffix == ".parquet":
                        self.client.log_artifact(run_id, str(path), "tables")
                for path in store.file_paths(manifest, "blobs/"):
                    self.client.log_artifact(run_id, str(path), "blobs")
        except BaseException:
            self.client.set_terminated(run_id, status="FAILED")
            raise
        self.client.set_terminated(run_id, status="FINISHED")
        return run_id

    def _log_batch(
        self,
        run_id: str,
        *,
        params: Mapping[str, str] | None = None,
        metrics: list[Any] | None = None,
        tags: Mapping[str, str] | None = None,
    ) -> None:
        from mlflow.entities import Param, RunTag

        for chunk in _chunks([Param(k, v) for k, v in (params or {}).items()], MAX_PARAMS):
            self.client.log_batch(run_id, params=chunk)
        for chunk in _chunks(list(metrics or []), MAX_METRICS):
            self.client.log_batch(run_id, metrics=chunk)
        for chunk in _chunks([RunTag(k, v) for k, v in (tags or {}).items()], MAX_TAGS):
            self.client.log_batch(run_id, tags=chunk)
