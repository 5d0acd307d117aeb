"""One settings object that owns every piece of state the pipeline writes.

All paths are absolute and live under the project's ``data/`` folder by default; each can
be moved by an environment variable:

===============================  ===========================================  ==============
environment variable             what                                         default
===============================  ===========================================  ==============
``ILCIRL_DATA_DIR``              root of all generated state                  ``<repo>/data``
``ILCIRL_ARTIFACT_ROOT``         content-addressed stage artifacts            ``<data>/artifacts``
``ILCIRL_STORE_URL``             the artifact store as a URL: a folder        ``<artifact root>``
                                 (``/path``, ``file:///path``, also on a
                                 shared filesystem) or an object store
                                 (``s3://bucket/prefix?endpoint=...``);
                                 wins over ``ILCIRL_ARTIFACT_ROOT``
``ILCIRL_PREFECT_HOME``          Prefect home (its SQLite DB, profiles)       ``<data>/prefect``
``ILCIRL_PREFECT_RESULTS``       Prefect's local result storage (no task      ``<prefect>/results``
                                 persists results; a failed flow run leaves
                                 its exception here; kept inside data/)
``MLFLOW_TRACKING_URI``          MLflow tracking store or server              ``sqlite:///<data>/mlflow.db``
``ILCIRL_MLFLOW_ARTIFACTS``      MLflow artifact location of the experiment   ``<data>/mlruns``
                                 (with an ``http(s)`` tracking server: unset
                                 means the server's own artifact store)
``ILCIRL_EXPERIMENT``            MLflow experiment name                       ``ilcirl``
``ILCIRL_CACHE_DIR``             derived files every data folder of this      ``~/.cache/ilcirl``
                                 machine may copy (an empty, migrated         (``$XDG_CACHE_HOME``
                                 Prefect database per Prefect version);       if set)
                                 always safe to delete
===============================  ===========================================  ==============

``<repo>`` is the source checkout this package was installed from (editable install), so
``ilcirl`` finds the repository's ``data/`` from any working directory. Outside a checkout
it falls back to the current directory.

Prefect reads its settings when it is first imported, so :func:`apply_prefect_env` must run
before that: ``tasks/__init__.py`` and ``flows/__init__.py`` call it on import.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("ilcirl")

#: Prefect settings we set only when the user has not (``os.environ.setdefault``)
PREFECT_DEFAULTS: dict[str, str] = {
    # telemetry off: also removes "database is locked" noise from the heartbeat
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    # the first migration of a fresh SQLite DB can take far longer than the default 20 s
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
    # tasks called outside a flow (``.fn``, notebooks) should not warn about the API
    "PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW": "ignore",
}


#: the console log format of ``ilcirl`` (:func:`flows.cli.main`)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def prefect_console_format() -> dict[str, str]:
    """Prefect's logging settings (environment variables) that make its console lines in
    another process (a sweep's Dask worker) look like :data:`LOG_FORMAT`'s, milliseconds
    included as ``logging``'s default ``asctime`` shows them."""
    fmt = LOG_FORMAT.replace("%(asctime)s", "%(asctime)s,%(msecs)03d")
    env = {
        f"PREFECT_LOGGING_FORMATTERS_STANDARD_{key}": fmt
        for key in ("FORMAT", "FLOW_RUN_FMT", "TASK_RUN_FMT")
    }
    return {**env, "PREFECT_LOGGING_FORMATTERS_STANDARD_DATEFMT": "%Y-%m-%d %H:%M:%S"}


def _repo_root() -> Path:
    here = Path(__file__).resolve().parent.parent
    if (here / "pyproject.toml").is_file() and (here / "ilcirl_core").is_dir():
        return here
    return Path.cwd().resolve()


def _cache_dir(data: Path) -> Path:
    """``ILCIRL_CACHE_DIR``, else ``$XDG_CACHE_HOME/ilcirl``, else ``~/.cache/ilcirl`` (the
    XDG base-directory default); ``<data>/cache`` for a user without a home directory."""
    for name, sub in (("ILCIRL_CACHE_DIR", ""), ("XDG_CACHE_HOME", "ilcirl")):
        raw = os.environ.get(name, "").strip()
        if raw:
            return (Path(raw).expanduser() / sub).resolve()
    try:
        return Path.home() / ".cache" / "ilcirl"
    except (RuntimeError, KeyError):  # no $HOME and no passwd entry
        return data / "cache"


def _path_env(name: str, default: Path) -> Path:
    raw = os.environ.get(name, "").strip()
    return Path(raw).expanduser().resolve() if raw else default


@dataclass(frozen=True)
class Settings:
    """Every state location of the pipeline (absolute paths).

    Attributes
    ----------
    repo_root
        The source checkout (or the working directory outside one).
    data_dir
        Root of all generated state.
    artifact_root
        ``<stage>/<key>/`` artifact folders live here (when the store is a local folder).
    store_url
        The artifact store: ``ILCIRL_STORE_URL`` if set, else ``artifact_root``.
    store_explicit
        Whether the store was chosen (``ILCIRL_STORE_URL`` or ``ILCIRL_ARTIFACT_ROOT``
        set), rather than the default under ``data/``.
    prefect_home
        ``PREFECT_HOME``: Prefect's SQLite database and profiles.
    prefect_results
        Prefect's local result storage. The stage tasks persist no results (the artifact
        store is the only cache); it is set so that nothing Prefect writes leaves ``data/``.
    mlflow_tracking_uri
        Tracking store: embedded SQLite by default, or an ``http(s)://`` server.
    mlflow_artifact_location
        Artifact location (URI) given to the experiment when it is created; ``None`` (the
        server's default) for an ``http(s)`` tracking server unless
        ``ILCIRL_MLFLOW_ARTIFACTS`` is set.
    experiment
        MLflow experiment name.
    cache_dir
        Derived files shared by the data folders of this machine (nothing in it is state:
        deleting it only makes the next fresh data folder slower to start).
    """

    repo_root: Path
    data_dir: Path
    artifact_root: Path
    prefect_home: Path
    prefect_results: Path
    mlflow_tracking_uri: str
    mlflow_artifact_location: str | None
    experiment: str
    store_url: str = ""
    store_explicit: bool = False
    cache_dir: Path = Path()

    @classmethod
    def from_env(cls) -> Settings:
        """Build the settings from the environment (see the module docstring)."""
        repo = _repo_root()
        data = _path_env("ILCIRL_DATA_DIR", repo / "data")
        prefect_home = _path_env("ILCIRL_PREFECT_HOME", data / "prefect")
        uri = os.environ.get("MLFLOW_TRACKING_URI", "").strip() or f"sqlite:///{data}/mlflow.db"
        artifact_root = _path_env("ILCIRL_ARTIFACT_ROOT", data / "artifacts")
        store_url = os.environ.get("ILCIRL_STORE_URL", "").strip()
        mlflow_artifacts: str | None = _path_env(
            "ILCIRL_MLFLOW_ARTIFACTS", data / "mlruns"
        ).as_uri()
        if (
            uri.startswith(("http://", "https://"))
            and not os.environ.get("ILCIRL_MLFLOW_ARTIFACTS", "").strip()
        ):
            mlflow_artifacts = None  # the server's artifact store, not this machine's disk
        return cls(
            repo_root=repo,
            data_dir=data,
            artifact_root=artifact_root,
            prefect_home=prefect_home,
            prefect_results=_path_env("ILCIRL_PREFECT_RESULTS", prefect_home / "results"),
            mlflow_tracking_uri=uri,
            mlflow_artifact_location=mlflow_artifacts,
            experiment=os.environ.get("ILCIRL_EXPERIMENT", "").strip() or "ilcirl",
            store_url=store_url or str(artifact_root),
            store_explicit=bool(store_url or os.environ.get("ILCIRL_ARTIFACT_ROOT", "").strip()),
            cache_dir=_cache_dir(data),
        )

    @property
    def locks_dir(self) -> Path:
        """Folder of the inter-process lock files (artifact keys, store initialisation)."""
        return self.data_dir / "locks"


@dataclass(frozen=True)
class Services:
    """The addresses a stage task needs, sent with every task to the worker that runs it.

    A Dask worker on another machine has its own environment and disk; what it must share
    with the submitting process travels as a task parameter instead.

    Attributes
    ----------
    store_url
        The artifact store (``ILCIRL_STORE_URL``, else the artifact root).
    tracking_uri
        The MLflow tracking store, for a stage that logs a child run.
    prefect_api_url
        The Prefect API the flow runs against. Prefect itself carries it to the worker
        with the task (its settings context); it is recorded here so a task can tell.
    """

    store_url: str
    tracking_uri: str
    prefect_api_url: str | None = None

    @classmethod
    def current(cls, settings: Settings | None = None) -> Services:
        """The services of this process (its settings and its ``PREFECT_API_URL``)."""
        s = settings or get_settings()
        api = configured_prefect_api() or None
        return cls(store_url=s.store_url, tracking_uri=s.mlflow_tracking_uri, prefect_api_url=api)


def configured_prefect_api() -> str:
    """The ``PREFECT_API_URL`` this process was given, stripped; ``""`` for none (a run then
    starts a temporary local server)."""
    return os.environ.get("PREFECT_API_URL", "").strip()


def get_settings() -> Settings:
    """The current settings, read from the environment on every call (cheap)."""
    return Settings.from_env()


def apply_prefect_env(settings: Settings | None = None) -> Settings:
    """Point Prefect at the project's state folders; call before Prefect is imported.

    Sets ``PREFECT_HOME`` and ``PREFECT_RESULTS_LOCAL_STORAGE_PATH`` from ``settings`` (so
    Prefect never writes into ``~/.prefect``), and the defaults of :data:`PREFECT_DEFAULTS`
    unless the user set them. If Prefect was already imported, its global settings are
    refreshed so the new values take effect.

    Parameters
    ----------
    settings
        Settings to apply; default :func:`get_settings`.

    Returns
    -------
    Settings
        The applied settings.
    """
    s = settings or get_settings()
    try:  # Prefect creates its home without parents; make sure the folder can exist
        s.prefect_home.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        log.warning("cannot create Prefect home %s: %s", s.prefect_home, err)
    os.environ["PREFECT_HOME"] = str(s.prefect_home)
    os.environ["PREFECT_RESULTS_LOCAL_STORAGE_PATH"] = str(s.prefect_results)
    for name, value in PREFECT_DEFAULTS.items():
        os.environ.setdefault(name, value)
    if "prefect.context" in sys.modules:
        from prefect.context import refresh_global_settings_context

        refresh_global_settings_context()
    return s
