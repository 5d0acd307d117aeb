"""What a pipeline run leaves in Prefect: per stage a markdown table and a link artifact,
the report link, and progress artifacts of the stages that computed.

On the one quick pipeline run of the session (fixture ``quick_run``), read back through
Prefect's client from the session's test server.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import pytest

from flows.registry import PIPELINE
from tasks.prefect_artifacts import ProgressArtifact, artifact_key, stage_markdown
from tasks.store import ArtifactStore

KEY_CHARS = set("abcdefghijklmnopqrstuvwxyz0123456789-")


def test_artifact_keys_are_lowercase_letters_digits_and_dashes() -> None:
    assert artifact_key("Quick_Run", "ilc_study", "summary") == "quick-run-ilc-study-summary"
    assert artifact_key("a  b", "--c--") == "a-b-c"
    assert set(artifact_key("Ü/x.y", "STAGE")) <= KEY_CHARS


def test_stage_markdown_lists_metrics_and_table_rows() -> None:
    manifest = {
        "stage": "rto",
        "key": "ab" * 32,
        "generation": "g1",
        "created_at": "now",
        "compute_seconds": 1.5,
        "metrics": {"objective": 0.123456789, "violations": 0, "nan_metric": None},
        "tables": ["trajectory"],
        "files": {"trajectory.parquet": {"rows": 41}},
    }
    text = stage_markdown(manifest, "computed")
    assert "| objective | 0.123457 |" in text
    assert "| violations | 0 |" in text
    assert "| trajectory | 41 |" in text
    assert "Computed" in text


def test_progress_artifact_is_created_lazily_and_throttled(monkeypatch) -> None:
    calls: list[tuple[str, float]] = []

    def create(progress: float, key: str, description: str) -> str:
        calls.append(("create", progress))
        return "id-1"

    def update(artifact_id: str, progress: float) -> None:
        assert artifact_id == "id-1"
        calls.append(("update", progress))

    import prefect.artifacts

    monkeypatch.setattr(prefect.artifacts, "create_progress_artifact", create)
    monkeypatch.setattr(prefect.artifacts, "update_progress_artifact", update)
    import tasks.prefect_artifacts

    # as inside a task run (outside one there is no artifact: tests/test_tasks.py)
    monkeypatch.setattr(tasks.prefect_artifacts, "in_a_prefect_run", lambda: True)
    p = ProgressArtifact("k", "stage", interval_s=3600)
    p.finish()
    assert calls == []  # nothing reported: no artifact (a stage taken from the store)
    p(1, 4)
    p(2, 4)  # within the interval: not sent
    p(4, 4)
    p.finish()
    assert calls == [("create", 25.0), ("update", 100.0)]


def _artifacts(quick_run: dict[str, Any]) -> list[Any]:
    from prefect import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    from tasks.tracking import Tracker

    tracker = Tracker(quick_run["settings"])
    parent = tracker.client.get_run(quick_run["result"]["parent_run_id"])
    flow_run_id = parent.data.tags["prefect_flow_run_id"]
    with get_client(sync_client=True) as client:
        return client.read_artifacts(
            artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run_id]))
        )


@pytest.mark.flow
@pytest.mark.slow
def test_flow_run_has_each_stages_markdown_and_link_artifacts(quick_run) -> None:
    arts = _artifacts(quick_run)
    by_key: dict[str, list[Any]] = {}
    for a in arts:
        assert a.key is None or set(a.key) <= KEY_CHARS
        by_key.setdefault(a.key, []).append(a)
    store = ArtifactStore(quick_run["settings"].artifact_root)
    for stage in PIPELINE:
        key = quick_run["result"]["stages"][stage]["key"]
        manifest = store.lookup(stage, key).manifest
        assert manifest is not None
        (md,) = by_key[artifact_key("quick", stage, "summary")]
        assert md.type == "markdown"
        assert md.task_run_id is not None
        assert key in md.data
        for name, value in manifest["metrics"].items():
            if isinstance(value, float):
                assert f"| {name} | {value:.6g} |" in md.data, (stage, name)
        (link,) = by_key[artifact_key("quick", stage, "folder")]
        assert link.type == "markdown"  # Prefect stores a link artifact as markdown
        folder = store.folder(manifest)
        assert folder.as_uri() in link.data
        assert (folder / "manifest.json").is_file()
    (report,) = by_key[artifact_key("quick", "report")]
    uri = report.data.split("](")[1].split(")")[0]
    page = Path(urlparse(uri).path)
    assert page.suffix == ".html" and page.is_file()
    # every stage that computed and reported progress has a progress artifact at 100 %
    progress = [a for a in arts if a.type == "progress"]
    assert progress, "no stage reported progress"
    for a in progress:
        assert float(a.data) == pytest.approx(100.0), a.key


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _stop(proc: Any) -> None:
    import os
    import signal
    import subprocess

    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def _base_env() -> dict[str, str]:
    import os

    base = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "ILCIRL_"))}
    base.pop("MLFLOW_TRACKING_URI", None)
    return base


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real ``prefect server start`` on loopback (its own home); yields its API URL."""
    import subprocess
    import sys
    import time
    import urllib.request

    tmp = tmp_path_factory.mktemp("prefect-server")
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    server_env = {
        **_base_env(),
        "PREFECT_HOME": str(tmp / "server-home"),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_UI_ENABLED": "false",
    }
    prefect_bin = Path(sys.executable).parent / "prefect"
    server = subprocess.Popen(
        [str(prefect_bin), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env=server_env,
        stdout=(tmp / "server.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        end = time.monotonic() + 180
        while True:
            try:
                with urllib.request.urlopen(url + "/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < end and server.poll() is None, "server did not start"
            time.sleep(1)
        yield url
    finally:
        _stop(server)


def _start_serve(tmp_path: Path, url: str, cron: str) -> Any:
    import subprocess
    import sys

    from tests.conftest import QUICK, QUICK_SMALL

    cmd = [str(Path(sys.executable).parent / "ilcirl"), "serve", "--config", str(QUICK)]
    cmd += ["--cron", cron]
    for o in QUICK_SMALL:
        cmd += ["--set", o]
    env = {**_base_env(), "ILCIRL_DATA_DIR": str(tmp_path / "data"), "PREFECT_API_URL": url}
    # the runner looks for due runs every 2 s rather than Prefect's default 10 s
    env["PREFECT_RUNNER_POLL_FREQUENCY"] = "2"
    return subprocess.Popen(
        cmd,
        env=env,
        cwd=tmp_path,
        stdout=(tmp_path / "serve.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def _cmdline(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return "(gone)"
    return f"[{state}] " + raw.replace(b"\0", b" ").decode(errors="replace")[:200]


def _descendants(pid: int) -> list[int]:
    from tasks._supervise import child_pids

    out, todo = [], [pid]
    while todo:
        kids = child_pids(todo.pop())
        out += kids
        todo += kids
    return out


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signame", "with_run"), [("SIGINT", False), ("SIGTERM", True), ("SIGINT", True)]
)
def test_serve_stops_promptly_on_a_signal(
    prefect_server: str, tmp_path: Path, signame: str, with_run: bool
) -> None:
    """``ilcirl serve`` exits within a few seconds of SIGINT or SIGTERM, idle or with a
    run of its deployment in progress, and leaves no process behind (the run is reported
    crashed). The run is requested through the API (``prefect deployment run`` does the
    same) rather than awaited from the cron: the runner treats both alike, and the cron
    path has a test of its own below."""
    import os
    import signal
    import time

    from prefect import get_client
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterName
    from prefect.settings import PREFECT_API_URL, temporary_settings

    serve = _start_serve(tmp_path, prefect_server, "0 3 1 1 *")
    log = tmp_path / "serve.log"
    try:
        end = time.monotonic() + 240

        def wait_for(needle: str) -> None:
            while needle not in log.read_text():
                assert serve.poll() is None, log.read_text()[-3000:]
                assert time.monotonic() < end, f"no {needle!r} within 4 min"
                time.sleep(0.2)

        wait_for("polling for scheduled runs")
        if with_run:  # into the stages: the flow-run process is computing
            with (
                temporary_settings({PREFECT_API_URL: prefect_server}),
                get_client(sync_client=True) as client,
            ):
                (dep,) = client.read_deployments(
                    deployment_filter=DeploymentFilter(
                        name=DeploymentFilterName(any_=["scheduled"])
                    )
                )
                client.create_flow_run_from_deployment(dep.id)
            wait_for("Beginning flow run")
            wait_for("not in store, computing")
        kids = _descendants(serve.pid)
        assert bool(kids) == with_run, kids
        t0 = time.monotonic()
        os.kill(serve.pid, getattr(signal, signame))
        code = serve.wait(30)
        took = time.monotonic() - t0
        print(f"ilcirl serve: {signame}, run in progress {with_run}: exit {code} in {took:.1f} s")
        assert code == 0
        assert took < 8.0, log.read_text()[-3000:]
        time.sleep(0.5)
        left = {k: _cmdline(k) for k in kids if Path(f"/proc/{k}").exists()}
        # an ended process not yet reaped by whoever inherited it ("[Z]") runs no more
        left = {k: cmd for k, cmd in left.items() if not cmd.startswith("[Z]")}
        assert left == {}, left
        if with_run:  # by its own engine, or by the runner once the process was killed
            text = log.read_text()
            assert "Finished in state Crashed" in text or "as crashed" in text
    finally:
        _stop(serve)


@pytest.mark.slow
def test_a_served_scheduled_run_completes_with_its_artifacts(
    prefect_server: str, tmp_path: Path
) -> None:
    """A real ``prefect server`` on loopback, ``ilcirl serve`` with a cron of every minute:
    the scheduled run completes, each stage's summary and folder artifacts and the run
    report's link are in the server's store."""
    import time

    from prefect import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId
    from prefect.settings import PREFECT_API_URL, temporary_settings

    url = prefect_server
    with temporary_settings({PREFECT_API_URL: url}), get_client(sync_client=True) as client:
        # the server is shared: runs of earlier tests (killed on purpose) are not this one's
        before = {r.id for r in client.read_flow_runs()}
    serve = _start_serve(tmp_path, url, "* * * * *")
    try:
        with temporary_settings({PREFECT_API_URL: url}), get_client(sync_client=True) as client:
            end = time.monotonic() + 600
            done = None
            while done is None:
                assert serve.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
                assert time.monotonic() < end, "no scheduled run completed in 10 min"
                runs = [r for r in client.read_flow_runs() if r.id not in before]
                done = next((r for r in runs if r.deployment_id and r.state.is_final()), None)
                time.sleep(5)
            assert done.state.is_completed(), done.state
            arts = client.read_artifacts(
                artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[done.id]))
            )
        keys = {a.key for a in arts}
        for stage in PIPELINE:
            assert artifact_key("quick", stage, "summary") in keys
            assert artifact_key("quick", stage, "folder") in keys
        # the run report: written, and linked (it failed with "matches 0 pipeline runs"
        # while the model logging pinned MLFLOW_TRACKING_URI to ./mlflow.db)
        (report,) = [a for a in arts if a.key == artifact_key("quick", "report")]
        page = Path(urlparse(report.data.split("](")[1].split(")")[0]).path)
        assert page.suffix == ".html" and page.is_file()
        assert page.is_relative_to(tmp_path / "data")
        assert "run report not written" not in (tmp_path / "serve.log").read_text()
        # nothing MLflow writes lands in the served process's working directory
        assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlruns").exists()
    finally:
        _stop(serve)
