"""Check in headless Chromium that ``ilcirl ui`` opens on the runs table of ``ilcirl``.

Creates a tracking store with one pipeline run and its stage runs (nested), starts
``ilcirl ui`` on a free port, loads the address it prints in headless Chromium, saves a
screenshot and checks that the page is MLflow's runs table: the parent run's name is on
it, and it counts as many runs as MLflow's REST API lists. Then stops the UI. (The test
suite makes the same checks of the runs table on a real pipeline run's store, in
``benchmarks/ui_check_run.py``, which uses this script's helpers.)

Run::

    .venv/bin/python benchmarks/ui_check.py [--out DIR]

Needs Debian's ``chromium`` (``apt-get install -y chromium chromium-driver``). Exit code
0 when every check holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("rto", "ltv", "ilc_study", "pretrain", "online", "baseline", "compare")
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1400,900",
    "--virtual-time-budget=20000",
]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def make_store(data: Path) -> str:
    """A tracking store with one pipeline run and a child run per stage; return its name."""
    os.environ["ILCIRL_DATA_DIR"] = str(data)
    sys.path.insert(0, str(REPO))
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

    from tasks.tracking import Tracker

    tracker = Tracker()
    tracker.check()
    name = "pipeline-uicheck"
    parent = tracker.start_pipeline(
        config={"name": "uicheck"}, config_hash="0" * 16, flow_run_id=None, run_name=name
    )
    for stage in STAGES:
        child = tracker.client.create_run(
            tracker.experiment_id(),
            tags={MLFLOW_PARENT_RUN_ID: parent, "stage": stage, "kind": "stage"},
            run_name=stage,
        )
        tracker.client.set_terminated(child.info.run_id)
    tracker.finish(parent)
    return name


def rest_run_count(base: str, experiment_id: str) -> int:
    """How many runs MLflow's REST API lists for the experiment."""
    body = json.dumps({"experiment_ids": [experiment_id], "max_results": 1000}).encode()
    req = urllib.request.Request(
        f"{base}/api/2.0/mlflow/runs/search",
        data=body,
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=30) as resp:
        return len(json.load(resp).get("runs", []))


def chromium(url: str, profile: Path, *what: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("chromium not found: apt-get install -y chromium chromium-driver")
    cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *what, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


def ui_env(data: Path) -> dict[str, str]:
    """The environment for a subprocess on the data folder ``data`` (no inherited stores)."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "MLFLOW_", "PREFECT_"))
    }
    env["ILCIRL_DATA_DIR"] = str(data)
    return env


@contextlib.contextmanager
def running_ui(data: Path) -> Iterator[tuple[str, str]]:
    """``ilcirl ui`` of this checkout on ``data`` and a free port: (printed address, base URL).

    Started as ``python -m flows.cli ui`` from the repository, so the checkout's code is
    the one that runs; stopped with SIGTERM on leaving.
    """
    port = _free_port()
    ui = subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "ui", "--port", str(port)],
        cwd=REPO,
        env=ui_env(data),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = ""
        end = time.monotonic() + 180
        assert ui.stdout is not None
        while time.monotonic() < end and not url:
            line = ui.stdout.readline()
            if not line:
                break
            m = re.search(r"runs of experiment 'ilcirl': (\S+)", line)
            url = m[1] if m else ""
        if not url:
            raise SystemExit("ilcirl ui printed no address")
        print(f"address printed by ilcirl ui: {url}")
        yield url, f"http://127.0.0.1:{port}"
    finally:
        ui.send_signal(signal.SIGTERM)
        ui.wait(timeout=60)


#: the printed address: the machine-learning runs table of an experiment
RUNS_TABLE = r"#/experiments/(\d+)/runs\?workflowType=machine_learning$"


def runs_table_checks(url: str, dom: str, run_name: str, n_runs: int) -> dict[str, bool]:
    """What the printed address ``url`` must show (its page's DOM ``dom``): the runs table,
    with the run ``run_name`` on it and ``n_runs`` runs counted (as REST lists them)."""
    return {
        "the address is the machine-learning runs table": re.search(RUNS_TABLE, url) is not None,
        f"the page shows the run {run_name!r}": run_name in dom,
        f"the page counts {n_runs} matching runs": re.search(
            rf"\b{n_runs}(</strong>)?\s+matching runs", dom
        )
        is not None,
        "the page is not the GenAI start page": "Send your first trace" not in dom,
    }


def report(checks: dict[str, bool], failures: list[str]) -> None:
    """Print an ``ok``/``FAIL`` line per check; append the failed ones to ``failures``."""
    for what, ok in checks.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {what}")
        if not ok:
            failures.append(what)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="folder for the screenshot")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="ilcirl-ui-"))
    out = args.out or work
    out.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    run_name = make_store(data)
    failures: list[str] = []
    with running_ui(data) as (url, base):
        exp_id = re.search(RUNS_TABLE, url)
        n_runs = rest_run_count(base, exp_id[1] if exp_id else "0")
        shot = out / "ilcirl-ui.png"
        chromium(url, work / "profile-a", f"--screenshot={shot}")
        dom = chromium(url, work / "profile-b", "--dump-dom").stdout
        (out / "ilcirl-ui.html").write_text(dom)
        checks = {
            f"REST lists the parent and {len(STAGES)} stage runs": n_runs == 1 + len(STAGES),
            **runs_table_checks(url, dom, run_name, n_runs),
            "a screenshot was taken": shot.is_file() and shot.stat().st_size > 10_000,
        }
        report(checks, failures)
        print(f"screenshot: {shot}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
