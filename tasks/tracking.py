"""MLflow tracking: one parent run per pipeline run, one child run per stage.

Everything goes through :class:`mlflow.tracking.MlflowClient` with explicit run ids: the
fluent API's active run is thread-local (and Prefect may run tasks in worker threads), so
children name their parent explicitly (tag ``mlflow.parentRunId``). Metrics, params and
tags are sent with ``MlflowClient.log_batch``, which splits them into batches the server
accepts, never one call per value.

Embedded by default (SQLite + artifact folder under ``data/``, see :mod:`tasks.settings`);
``MLFLOW_TRACKING_URI=http://host:port`` switches to a server. :meth:`Tracker.check` is
called before any compute: it fails with a clear :class:`TrackingError` when the store
cannot be reached or its SQLite file is damaged, and marks ``KILLED`` the runs whose
process is gone (every run carries the path of its process's liveness lock, tag
``ilcirl.alive``).

What the runs record (params, metrics, files, dataset inputs) and the fluent URI scope for
model logging: :mod:`tasks.mlflow_logging`.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import subprocess
import time
import urllib.error
import urllib.request
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasks import _locks
from tasks.mlflow_logging import (
    flatten,
    log_datasets,
    log_files,
    log_stage_contents,
    log_stage_scalars,
)
from tasks.settings import Settings, get_settings
from tasks.store import ArtifactStore, Manifest

if TYPE_CHECKING:
    from tasks.objstore import ObjectStore

log = logging.getLogger("ilcirl.tracking")

# Two of MLflow's hints that say nothing about what this project logs, printed once per
# table on every run otherwise: its local artifact dataset source is registered twice (it
# picks that class either way), and integer columns cannot hold missing values (the
# tables and the controller's batch/step inputs never have any).
warnings.filterwarnings("ignore", "The specified dataset source can be interpreted", UserWarning)
warnings.filterwarnings("ignore", "Hint: Inferred schema contains integer", UserWarning)

#: experiment tag MLflow's UI reads to open an experiment in its machine-learning view
#: (runs table) rather than the GenAI one (traces); MLflow sets it itself when a user
#: picks the experiment type in the UI
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND_ML = "custom_model_development"
#: run tag: the liveness lock of the process that created the run
ALIVE_TAG = "ilcirl.alive"
#: run tag of a store hit: the run that computed its artifact (and logged its contents)
COMPUTED_BY_TAG = "ilcirl.computed_by_run"


class TrackingError(RuntimeError):
    """The MLflow tracking store cannot be reached or initialised."""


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


def experiment_url(ui: str, experiment_id: str) -> str:
    """The runs table of an experiment in MLflow's UI (machine-learning view)."""
    return f"{ui.rstrip('/')}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"


def run_url(ui: str, experiment_id: str, run_id: str) -> str:
    """The page of one run in MLflow's UI (machine-learning view)."""
    return (
        f"{ui.rstrip('/')}/#/experiments/{experiment_id}/runs/{run_id}"
        "?workflowType=machine_learning"
    )


def check_sqlite(db: Path) -> None:
    """Fail if the SQLite file ``db`` exists but is damaged (``PRAGMA quick_check``).

    Takes milliseconds for a study's store. A damaged store would otherwise take every
    later run's writes into a malformed file. The connection may write: a process killed
    inside a transaction leaves a hot journal, which SQLite rolls back when the next
    writer opens the file (a read-only connection cannot, and fails as if damaged).

    Raises
    ------
    TrackingError
        Saying what is damaged and what to do; the artifact store is not touched.
    """
    if not db.is_file() or db.stat().st_size == 0:
        return
    try:
        with sqlite3.connect(f"file:{db}?mode=rw", uri=True, timeout=30) as conn:
            rows = conn.execute("PRAGMA quick_check").fetchall()
        problem = "; ".join(str(r[0]) for r in rows[:3]) if rows != [("ok",)] else ""
        problem = " ".join(problem.split())
    except sqlite3.DatabaseError as err:
        problem = str(err)
    if problem:
        raise TrackingError(
            f"the MLflow store {db} is damaged (SQLite: {problem}). The artifact store is "
            f"intact, so nothing computed is lost: move the damaged file aside (`mv {db} "
            f"{db}.damaged`) to start a new tracking store (runs then log there), or "
            "restore it from a backup"
        )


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

    @property
    def ui_address(self) -> str | None:
        """Where MLflow's UI for this store is served, if known.

        The tracking server itself for an ``http(s)`` URI; ``ILCIRL_MLFLOW_UI`` if set
        (e.g. where ``ilcirl ui`` serves the embedded store); else ``None``.
        """
        if self.uri.startswith(("http://", "https://")):
            return self.uri.rstrip("/")
        return os.environ.get("ILCIRL_MLFLOW_UI", "").strip().rstrip("/") or None

    # ------------------------------------------------------------------------ reachability
    def check(self, timeout_s: float = 5.0) -> str:
        """Fail fast if the tracking store is unusable; return the experiment id.

        For ``http(s)`` URIs the server's ``/health`` endpoint must answer within
        ``timeout_s``; for the embedded SQLite store its folder must be writable and its
        file intact. Then the experiment is created if needed (under a file lock, so two
        processes starting on a fresh store do not race the schema migration), and runs
        left ``RUNNING`` by killed processes are marked ``KILLED``.

        Raises
        ------
        TrackingError
            With the URI, the cause and what to do about it.
        """
        if self.uri.startswith(("http://", "https://")):
            self._check_server(timeout_s)
        elif self.uri.startswith("sqlite:///"):
            self._check_sqlite_folder()
        exp_id = self.experiment_id()
        self.reap_dead_runs()
        return exp_id

    def _check_server(self, timeout_s: float) -> None:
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

    def _check_sqlite_folder(self) -> None:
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
        check_sqlite(db)

    def experiment_id(self) -> str:
        """Id of the project's experiment, created (with its artifact location) if absent.

        The experiment carries ``mlflow.experimentKind=custom_model_development``, so
        MLflow's UI opens it on its runs table, not on the GenAI traces page.
        """
        if self._experiment_id is not None:
            return self._experiment_id
        name = self.settings.experiment
        try:
            with _locks.file_lock(self.settings.locks_dir / "mlflow-init.lock", "MLflow setup"):
                exp = self.client.get_experiment_by_name(name)
                if exp is None:
                    exp_id = self.client.create_experiment(
                        name,
                        artifact_location=self.settings.mlflow_artifact_location,
                        tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND_ML},
                    )
                else:
                    exp_id = exp.experiment_id
                    if EXPERIMENT_KIND_TAG not in exp.tags:  # a user's own choice is kept
                        self.client.set_experiment_tag(
                            exp_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND_ML
                        )
        except TrackingError:
            raise
        except Exception as err:
            raise TrackingError(f"MLflow store {self.uri!r} is not usable: {err}") from err
        self._experiment_id = str(exp_id)
        return self._experiment_id

    # --------------------------------------------------------------------------- liveness
    def _alive_tag(self) -> str:
        """The liveness lock of this process, for tag ``ilcirl.alive``."""
        return str(_locks.process_alive(self.settings.locks_dir))

    def reap_dead_runs(self) -> list[str]:
        """Mark ``KILLED`` the runs left ``RUNNING`` by a process that is gone.

        A run is judged by the liveness lock of the process that created it (tag
        ``ilcirl.alive``): a lock nobody holds means the process ended without closing the
        run (``kill -9``, OOM, power). Runs without that tag, or whose lock file is not on
        this machine, are left alone. Returns the run ids marked.
        """
        runs = self.client.search_runs(
            [self.experiment_id()], "attributes.status = 'RUNNING'", max_results=1000
        )
        marked = []
        for run in runs:
            path = run.data.tags.get(ALIVE_TAG)
            if not path or _locks.alive(Path(path)) is not False:
                continue
            self.client.set_tag(run.info.run_id, "ilcirl.ended", "process gone (killed)")
            self.client.set_terminated(run.info.run_id, status="KILLED")
            marked.append(run.info.run_id)
        _locks.forget_dead(self.settings.locks_dir)
        if marked:
            log.warning("marked %d MLflow run(s) of killed processes as KILLED", len(marked))
        return marked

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
        from mlflow.entities import Param
        from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

        all_tags = {
            MLFLOW_RUN_NAME: run_name,
            "config_hash": config_hash,
            "git_commit": git_commit(self.settings.repo_root),
            "prefect_flow_run_id": str(flow_run_id or "none"),
            "kind": "pipeline",
            ALIVE_TAG: self._alive_tag(),
            **dict(tags or {}),
        }
        run = self.client.create_run(self.experiment_id(), tags=all_tags, run_name=run_name)
        run_id = run.info.run_id
        params = [Param(k, v) for k, v in flatten(config).items()]
        self.client.log_batch(run_id, params=params)
        self.client.log_dict(run_id, dict(config), "config.json")
        return run_id

    def finish(
        self, run_id: str, status: str = "FINISHED", tags: Mapping[str, str] | None = None
    ) -> None:
        """Close a run (``FINISHED`` or ``FAILED``), optionally adding tags first."""
        if tags:
            self.set_tags(run_id, tags)
        self.client.set_terminated(run_id, status=status)

    def set_tags(self, run_id: str, tags: Mapping[str, str]) -> None:
        """Set several tags of a run in one request."""
        from mlflow.entities import RunTag

        self.client.log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_metrics(self, run_id: str, values: Mapping[str, float], step: int = 0) -> None:
        """Log scalar metrics of a run at ``step`` in one batch."""
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        metrics = [Metric(k, float(v), now, step) for k, v in values.items()]
        self.client.log_batch(run_id, metrics=metrics)

    def log_stage(  # long: its numpydoc docstring
        self,
        parent_run_id: str,
        manifest: Manifest,
        *,
        source: str,
        store: ArtifactStore | ObjectStore,
        config_hash: str | None = None,
        tags: Mapping[str, str] | None = None,
        upstream: Mapping[str, Manifest] | None = None,
        mlflow_tables: Sequence[str] = (),
        extra: Callable[[str], None] | None = None,
    ) -> str:
        """Record one stage as a child run of ``parent_run_id``; return the child's run id.

        Params are the config fields the stage reads; metrics the manifest's scalars (step
        0) and the series table (``step=`` per batch/episode); artifacts the manifest and the
        figures, plus the Parquet tables and blobs when the stage was computed in this run.
        Dataset inputs: every table the stage produced and every table of its upstream
        stages (:func:`tasks.mlflow_logging.log_datasets`).

        A store hit whose artifact was computed by a run of this tracking store gets only
        its tags, params and scalar metrics, and a link to that run (tag
        ``ilcirl.computed_by_run`` and the run's note): the series, figures, datasets and
        model are that run's, and logging them again would cost seconds per stage. A hit
        computed elsewhere (another tracking store sharing the artifact store) is logged
        in full.

        Parameters
        ----------
        parent_run_id
            The pipeline run.
        manifest
            The stage's artifact manifest (verified by the store).
        source
            ``computed``, ``recomputed`` or ``store`` (artifact store hit, tagged
            ``cache_hit=true``).
        store
            The store holding the artifact.
        config_hash
            Hash of the whole config, repeated on the child for searching.
        tags
            More tags for the child run.
        upstream
            The manifests of the stages it consumed, logged as its input datasets.
        mlflow_tables
            Tables of the stage also logged with ``log_table`` (``tables/<name>.json``,
            rendered in the UI).
        extra
            ``extra(run_id)``: more logging before the run is closed; an exception in it is
            logged as a warning (tag ``ilcirl.extra_failed``), the run still finishes.
        """
        from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME, MLFLOW_RUN_NOTE

        stage, key = manifest["stage"], manifest["key"]
        computed = source in ("computed", "recomputed")
        all_tags = {
            MLFLOW_PARENT_RUN_ID: parent_run_id,
            MLFLOW_RUN_NAME: stage,
            "kind": "stage",
            "stage": stage,
            "stage_version": str(manifest["version"]),
            "artifact_key": key,
            "artifact_path": store.location(manifest),
            "artifact_generation": str(manifest["generation"]),
            "cache_hit": "false" if computed else "true",
            "cache_source": source,
            "upstream_keys": ",".join(f"{k}={v}" for k, v in manifest["upstream"].items()),
            ALIVE_TAG: self._alive_tag(),
            **({"config_hash": config_hash} if config_hash else {}),
            **dict(tags or {}),
        }
        origin = None if computed else self.computing_run(key)
        if origin is not None:
            all_tags[COMPUTED_BY_TAG] = origin
            all_tags[MLFLOW_RUN_NOTE] = self._link_note(origin)
        run = self.client.create_run(self.experiment_id(), tags=all_tags, run_name=stage)
        run_id = run.info.run_id
        if origin is not None:  # a store hit: scalars and params here, the rest over there
            log_stage_scalars(self.client, run_id, manifest)
            self.client.set_terminated(run_id, status="FINISHED")
            return run_id
        try:
            log_stage_contents(self.client, run_id, manifest, store, computed)
            log_datasets(self.client, run_id, manifest, store, upstream or {})
            if mlflow_tables:
                tables = store.load_tables(manifest)
                for name in mlflow_tables:
                    self.client.log_table(run_id, tables[name], f"tables/{name}.json")
        except BaseException:
            self.client.set_terminated(run_id, status="FAILED")
            raise
        if extra is not None:
            try:
                extra(run_id)
            except Exception as err:  # e.g. a model that cannot be logged: the stage stands
                log.warning(
                    "%s: extra MLflow logging failed: %s: %s", stage, type(err).__name__, err
                )
                self.client.set_tag(run_id, "ilcirl.extra_failed", f"{type(err).__name__}: {err}")
        self.client.set_terminated(run_id, status="FINISHED")
        return run_id

    def computing_run(self, key: str) -> str | None:
        """The latest run of this store that computed the artifact ``key``, if any."""
        runs = self.client.search_runs(
            [self.experiment_id()],
            f"tags.artifact_key = '{key}' and tags.cache_hit = 'false' "
            "and attributes.status = 'FINISHED'",
            max_results=1,
            order_by=["attributes.start_time DESC"],
        )
        return runs[0].info.run_id if runs else None

    def _link_note(self, origin: str) -> str:
        where = f"#/experiments/{self.experiment_id()}/runs/{origin}"
        return (
            "Taken from the artifact store. Its series, figures, tables, datasets and model "
            f"are logged with the run that computed it: [{origin}]({where})."
        )

    def log_files(self, run_id: str, paths: Iterable[Path], folder: str | None = None) -> None:
        """Copy files into a run's artifacts (under ``folder``)."""
        log_files(self.client, run_id, paths, folder)
