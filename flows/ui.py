"""``ilcirl ui``: MLflow's UI on the embedded store, opened on the ``ilcirl`` runs table.

The server runs supervised (:class:`tasks._supervise.Supervised`): its process group —
``mlflow ui``, its uvicorn workers and its job runners — stops when ``ilcirl ui`` gets
SIGTERM, SIGINT (Ctrl-C) or SIGHUP, and dies with it if it is killed outright. The address
printed is the experiment's runs table in MLflow's machine-learning view
(``#/experiments/<id>/runs?workflowType=machine_learning``): MLflow 3's start page is its
GenAI view, which shows no runs.

The server is sized for the person at the machine: one uvicorn worker (MLflow's default is
four, each importing all of MLflow: on a 2-core machine they took most of the UI's start)
and no job runner (MLflow's runner executes GenAI scorer jobs, which nothing here submits).
``--workers`` asks for more workers where several people browse one store.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
import urllib.error
import urllib.request
import webbrowser
from collections.abc import Callable
from types import FrameType

from tasks._supervise import Supervised
from tasks.settings import get_settings
from tasks.tracking import Tracker, experiment_url

#: the environment of ``mlflow ui``: no job runner (see the module docstring)
UI_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}

#: a deprecation MLflow's server meets in its own import of Starlette (two lines of source
#: on every start that no user of this command can act on)
QUIET_WARNINGS = "ignore:starlette.middleware.wsgi is deprecated"


def ui_env(base: dict[str, str]) -> dict[str, str]:
    """The server's environment: ``base`` with :data:`UI_ENV`, and :data:`QUIET_WARNINGS`
    after any warning filters ``base`` sets (``PYTHONWARNINGS``)."""
    env = {**base, **UI_ENV}
    prior = base.get("PYTHONWARNINGS", "")
    env["PYTHONWARNINGS"] = f"{prior},{QUIET_WARNINGS}" if prior else QUIET_WARNINGS
    return env


def ui_command(port: int = 5000, host: str = "127.0.0.1", workers: int = 1) -> list[str]:
    """The ``mlflow ui`` command line for the embedded store, bound to ``host``."""
    s = get_settings()
    return [
        sys.executable,
        "-m",
        "mlflow",
        "ui",
        "--backend-store-uri",
        s.mlflow_tracking_uri,
        "--default-artifact-root",
        s.mlflow_artifact_location or (s.data_dir / "mlruns").as_uri(),
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        str(workers),
    ]


def wait_healthy(
    base: str,
    server: Supervised,
    timeout_s: float = 120.0,
    cancelled: Callable[[], bool] = lambda: False,
) -> bool:
    """Poll ``<base>/health`` until it answers, the server exits, time is up or ``cancelled``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and server.running() and not cancelled():
        try:
            with urllib.request.urlopen(f"{base}/health", timeout=2) as resp:
                if resp.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.3)
    return False


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    """Whether ``host:port`` cannot be bound now (another server listens there)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            sock.bind((host, port))
        except OSError:
            return True
    return False


def serve_ui(port: int = 5000, open_browser: bool = False, workers: int = 1) -> int:
    """Run MLflow's UI until a signal stops it; return the exit code.

    Prints the address of the ``ilcirl`` experiment's runs table once the server answers.
    """
    tracker = Tracker()
    exp_id = tracker.experiment_id()  # created (as a machine-learning experiment) if absent
    base = f"http://127.0.0.1:{port}"
    url = experiment_url(base, exp_id)
    server = Supervised(ui_command(port, workers=workers), env=ui_env(dict(os.environ)))
    stopping: list[int] = []

    def stop(signum: int, frame: FrameType | None) -> None:
        stopping.append(signum)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, stop)
    print(f"MLflow UI for {tracker.uri} starting on {base} (Ctrl-C stops)", flush=True)
    if wait_healthy(base, server, cancelled=lambda: bool(stopping)):
        print(f"runs of experiment {tracker.settings.experiment!r}: {url}", flush=True)
        if open_browser:
            webbrowser.open(url)
    while server.running() and not stopping:
        time.sleep(0.3)
    code = server.stop()
    if stopping:
        return 128 + stopping[0] if stopping[0] != signal.SIGINT else 130
    if code:
        print(f"ilcirl ui: mlflow ui exited with code {code}", file=sys.stderr)
    return int(code or 0)
