"""Child servers and stage processes die with their parent; runs of killed processes are
marked at the next start.

Each test runs the installed ``ilcirl`` script in a subprocess on a data folder of its own
and kills it the way the OOM killer or a user would.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import QUICK

ILCIRL = Path(sys.executable).with_name("ilcirl")
SMALL = ["--set", "online.episodes=2", "--set", "ilc.batches=2", "--set", "pretrain.episodes=1"]

pytestmark = pytest.mark.slow


def _env(data: Path) -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "PREFECT_", "MLFLOW_"))
    }
    env["ILCIRL_DATA_DIR"] = str(data)
    env["ILCIRL_WORKERS"] = "2"  # stage processes, whatever the machine's cores
    return env


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(1)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _processes_of(data: Path) -> list[str]:
    """Running processes started for ``data`` (their environment names it; Linux /proc)."""
    marker = f"ILCIRL_DATA_DIR={data}".encode()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if marker not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        out.append(f"{entry.name}: {cmd[:160]}")
    return out


def _wait_gone(port: int, data: Path, timeout_s: float = 20.0) -> tuple[bool, list[str]]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if not _listening(port) and not _processes_of(data):
            return True, []
        time.sleep(0.3)
    return False, _processes_of(data)


def _lines_until(proc: subprocess.Popen[str], pattern: str, timeout_s: float) -> re.Match[str]:
    end = time.monotonic() + timeout_s
    seen = []
    assert proc.stdout is not None
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        m = re.search(pattern, line)
        if m:
            return m
    proc.kill()
    raise AssertionError(f"{pattern!r} not seen; output:\n{''.join(seen)[-3000:]}")


@pytest.fixture
def started() -> Iterator[list[subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_kill_9_of_the_main_process_leaves_no_server_and_the_next_run_marks_it(
    tmp_path: Path, started: list[subprocess.Popen[str]]
) -> None:
    data = tmp_path / "data"
    cmd = [str(ILCIRL), "run", "--config", str(QUICK), *SMALL]
    proc = subprocess.Popen(
        cmd, env=_env(data), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    started.append(proc)
    port = int(_lines_until(proc, r"temporary Prefect server on http://127\.0\.0\.1:(\d+)", 120)[1])
    # stages compute in stage processes now (two cores by default), beside each other
    _lines_until(proc, r"computing in a stage process", 180)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    gone, left = _wait_gone(port, data)
    assert gone, f"left running after kill -9: {left}"

    again = subprocess.run(cmd, env=_env(data), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{data}/mlflow.db")
    exp = client.get_experiment_by_name("ilcirl")
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'pipeline'")
    assert sorted(p.info.status for p in parents) == ["FINISHED", "KILLED"]
    running = client.search_runs([exp.experiment_id], "attributes.status = 'RUNNING'")
    assert running == []
    with sqlite3.connect(data / "prefect" / "prefect.db") as db:
        states = sorted(r[0] for r in db.execute("SELECT state_name FROM flow_run"))
    assert states == ["Completed", "Crashed"]
    assert list((data / "artifacts").glob("*/.tmp/*")) == []  # the killed write is cleaned
    assert not (data / "prefect" / "results").exists() or not any(
        (data / "prefect" / "results").iterdir()
    )


def test_an_interrupt_of_the_main_process_alone_stops_the_run_without_tracebacks(
    tmp_path: Path, started: list[subprocess.Popen[str]]
) -> None:
    """SIGINT to the main process only (a scheduler's stop, ``kill -INT``), not its group:
    the stage processes it stops end their stages as cancelled, not as failures with a
    traceback each, and the next run computes what is missing."""
    data = tmp_path / "data"
    cmd = [str(ILCIRL), "run", "--config", str(QUICK), *SMALL]
    proc = subprocess.Popen(
        cmd,
        env=_env(data),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # not inherited ignored
    )
    started.append(proc)
    _lines_until(proc, r"computing in a stage process", 180)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out[-3000:]
    assert "Traceback" not in out and "BrokenProcessPool" not in out, out[-3000:]
    assert "the run's stage processes were stopped" in out and "interrupted" in out
    again = subprocess.run(cmd, env=_env(data), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_ui_takes_the_mlflow_server_and_its_workers_along(
    tmp_path: Path, started: list[subprocess.Popen[str]], how: signal.Signals
) -> None:
    data = tmp_path / "data"
    port = _free_port()
    proc = subprocess.Popen(
        [str(ILCIRL), "ui", "--port", str(port)],
        env=_env(data),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    started.append(proc)
    _lines_until(proc, r"runs of experiment 'ilcirl': http", 180)
    assert _listening(port)
    assert len(_processes_of(data)) >= 4  # ilcirl, its supervisor, mlflow ui, its uvicorn
    proc.send_signal(how)
    code = proc.wait(timeout=30)
    assert code == (128 + signal.SIGTERM if how == signal.SIGTERM else -signal.SIGKILL)
    gone, left = _wait_gone(port, data)
    assert gone, f"left running after {how.name}: {left}"
