"""A sweep on a Dask cluster whose workers share nothing with the submitting process but
the servers: an S3-compatible object store (moto's server), a Prefect server, an MLflow
server, a Dask scheduler and two workers, all started here on loopback as subprocesses.

The workers run with a clean environment (no ``ILCIRL_*``, ``PREFECT_*`` or ``MLFLOW_*``
variable; only AWS credentials, which a real machine has from its own chain) and a working
directory of their own; ``ILCIRL_DATA_DIR`` points each at its own empty folder, standing
for the ``data/`` of a checkout on another machine. Whatever a worker needs travels with
its tasks.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pytest

from flows.registry import load_stages, stage_keys
from flows.sweep import branch_configs
from tests.cli_runs import assert_exits_promptly, run_cli
from tests.conftest import QUICK, REPO

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
SCENARIOS, SEEDS = ["paper", "stationary"], ["0", "1"]
TINY = (
    "ilc.batches=2",
    "pretrain.episodes=1",
    "pretrain.bc_batches=2",
    "online.episodes=2",
    "online.eval_every=1",
    "online.eval_episodes=1",
    "online.continuation_episodes=1",
    "ltv.validation_batches=1",
)
AWS = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}
BUCKET = "ilcirl"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _clean_env(home: Path, **extra: str) -> dict[str, str]:
    """A machine's bare environment: PATH, HOME, a locale, and what is given."""
    home.mkdir(parents=True, exist_ok=True)
    return {"PATH": f"{BIN}:/usr/bin:/bin", "HOME": str(home), "LANG": "C.UTF-8", **extra}


def _wait(what: str, ok, proc: subprocess.Popen, log: Path, timeout_s: float = 180) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited ({proc.returncode}): {log.read_text()[-2000:]}")
        try:
            if ok():
                return
        except OSError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"{what} did not start in {timeout_s:.0f} s: {log.read_text()[-2000:]}")


def _http_ok(url: str) -> bool:
    with urllib.request.urlopen(url, timeout=2) as resp:
        return resp.status == 200


def _port_open(port: int) -> bool:
    with socket.create_connection(("127.0.0.1", port), timeout=1):
        return True


@dataclass
class Cluster:
    """The servers and workers of the test, and the folders that stand for machines."""

    base: Path
    procs: list[subprocess.Popen] = field(default_factory=list)
    s3: str = ""
    prefect: str = ""
    mlflow: str = ""
    scheduler: str = ""
    workers: list[Path] = field(default_factory=list)

    def start(self, name: str, cmd: list[str], env: dict[str, str], cwd: Path) -> subprocess.Popen:
        log = self.base / f"{name}.log"
        cwd.mkdir(parents=True, exist_ok=True)
        with log.open("ab") as out:
            proc = subprocess.Popen(
                cmd, env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
            # a worker's or server's own children, should any have outlived it
            if _group_alive(proc.pid):
                os.killpg(proc.pid, signal.SIGKILL)

    def store_url(self, prefix: str) -> str:
        return f"s3://{BUCKET}/{prefix}?endpoint={self.s3}&lease=6&grace=0"

    def submit_env(self, home: Path, prefix: str) -> dict[str, str]:
        """The submitting machine: its own data folder, and the servers' addresses."""
        return _clean_env(
            home,
            ILCIRL_DATA_DIR=str(home / "data"),
            ILCIRL_STORE_URL=self.store_url(prefix),
            PREFECT_API_URL=self.prefect,
            MLFLOW_TRACKING_URI=self.mlflow,
            **AWS,
        )

    def wait_workers(self, n: int = 2, timeout_s: float = 120) -> None:
        from distributed import Client

        with Client(self.scheduler, timeout=30) as client:
            client.wait_for_workers(n, timeout=timeout_s)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    """moto's S3 server, ``prefect server start``, ``mlflow server``, ``dask scheduler`` and
    two ``dask worker``s, each a subprocess in a session of its own; all stopped after."""
    pytest.importorskip("moto")
    base = tmp_path_factory.mktemp("cluster")
    c = Cluster(base)
    try:
        port = _free_port()
        servers = base / "servers"
        env = _clean_env(servers / "home")
        p = c.start(
            "s3", [str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(port)], env, servers
        )
        c.s3 = f"http://127.0.0.1:{port}"
        _wait("moto server", lambda: _port_open(port), p, base / "s3.log")

        port = _free_port()
        env = _clean_env(
            servers / "home",
            PREFECT_HOME=str(servers / "prefect"),
            PREFECT_SERVER_ANALYTICS_ENABLED="false",
        )
        cmd = [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1"]
        # its services stay on: task runs reach the database through the task-run recorder
        cmd += ["--port", str(port), "--no-ui", "--no-scheduler", "--no-late-runs"]
        p = c.start("prefect", cmd, env, servers)
        c.prefect = f"http://127.0.0.1:{port}/api"

        port_m = _free_port()
        cmd = [str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(port_m)]
        cmd += ["--workers", "1", "--backend-store-uri", f"sqlite:///{servers}/mlflow.db"]
        cmd += ["--artifacts-destination", str(servers / "mlflow-artifacts")]
        m = c.start("mlflow", cmd, _clean_env(servers / "home"), servers)
        c.mlflow = f"http://127.0.0.1:{port_m}"

        port_d = _free_port()
        cmd = [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port_d)]
        d = c.start("scheduler", [*cmd, "--no-dashboard"], _clean_env(servers / "home"), servers)
        c.scheduler = f"tcp://127.0.0.1:{port_d}"
        for i in (1, 2):
            machine = base / f"worker{i}"
            env = _clean_env(machine / "home", ILCIRL_DATA_DIR=str(machine / "data"), **AWS)
            cmd = [str(BIN / "dask"), "worker", c.scheduler, "--nworkers", "1", "--nthreads", "1"]
            cmd += ["--no-dashboard", "--name", f"w{i}", "--local-directory", str(machine / "dask")]
            c.start(f"worker{i}", cmd, env, machine / "cwd")
            c.workers.append(machine)
        _wait("prefect server", lambda: _http_ok(c.prefect + "/health"), p, base / "prefect.log")
        _wait("mlflow server", lambda: _http_ok(c.mlflow + "/health"), m, base / "mlflow.log")
        _wait("dask scheduler", lambda: _port_open(port_d), d, base / "scheduler.log")
        c.wait_workers(2)
        import boto3

        boto3.client("s3", endpoint_url=c.s3, **_boto_kwargs()).create_bucket(Bucket=BUCKET)
        yield c
    finally:
        c.stop()


def _boto_kwargs() -> dict[str, str]:
    return {
        "aws_access_key_id": AWS["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": AWS["AWS_SECRET_ACCESS_KEY"],
        "region_name": AWS["AWS_DEFAULT_REGION"],
    }


def _sweep_cmd(*extra: str, overrides: tuple[str, ...] = TINY) -> list[str]:
    cmd = [str(BIN / "ilcirl"), "sweep", "--config", str(QUICK), "--seeds", *SEEDS]
    cmd += ["--scenarios", *SCENARIOS, *extra]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def _run(cmd: list[str], env: dict[str, str], cwd: Path, log: Path, timeout_s: float = 900) -> str:
    cwd.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout_s)
    log.write_text(proc.stdout + proc.stderr)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    return proc.stdout


def _store(c: Cluster, prefix: str):
    """A reader of the bucket from this test process (its own client and credentials)."""
    import boto3
    from botocore.config import Config

    from tasks.objstore import ObjectStore

    client = boto3.client(
        "s3", endpoint_url=c.s3, config=Config(s3={"addressing_style": "path"}), **_boto_kwargs()
    )
    return ObjectStore(c.store_url(prefix), client=client)


def _expected_keys(overrides: tuple[str, ...]) -> dict[str, set[str]]:
    stages = load_stages()
    out: dict[str, set[str]] = {}
    for b in branch_configs(str(QUICK), SCENARIOS, [int(s) for s in SEEDS], overrides):
        for name, key in stage_keys(stages, b.cfg).items():
            out.setdefault(name, set()).add(key)
    return out


def _local_files(folder: Path) -> list[Path]:
    """Files of the artifact store's kinds anywhere under ``folder``."""
    if not folder.exists():
        return []
    return [p for p in folder.rglob("*") if p.name == "manifest.json" or p.suffix == ".parquet"]


def _prefect_runs(api: str) -> tuple[list[dict], list[dict]]:
    def post(path: str, body: dict) -> list[dict]:
        req = urllib.request.Request(
            api + path, json.dumps(body).encode(), {"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(req, timeout=30) as resp:
            return json.loads(resp.read())

    flows = post("/flow_runs/filter", {"limit": 200})
    ids = [f["id"] for f in flows]
    tasks = post("/task_runs/filter", {"flow_runs": {"id": {"any_": ids}}, "limit": 200})
    return flows, tasks


# one end-to-end scenario
def test_a_sweep_on_remote_workers_keeps_every_artifact_in_the_object_store(cluster: Cluster):
    c = cluster
    repo_artifacts = _local_files(REPO / "data")
    submit = c.base / "submit"
    out = _run(
        _sweep_cmd("--address", c.scheduler),
        c.submit_env(submit, "tiny"),
        submit / "cwd",
        c.base / "sweep-cluster.log",
    )
    run_id = re.search(r"MLflow sweep run (\w+)", out).group(1)  # type: ignore[union-attr]
    output = Path(re.search(r"sweep \w+: (\S+) \(", out).group(1))  # type: ignore[union-attr]

    # nothing of the store on any machine's disk: the workers', the submitting one's
    for worker in c.workers:
        assert _local_files(worker) == [], worker
    assert not (submit / "data" / "artifacts").exists()
    assert [p for p in _local_files(submit) if "sweeps" not in p.parts] == []
    assert _local_files(REPO / "data") == repo_artifacts
    # every key of the sweep is in the object store and verifies (a fresh reader)
    store = _store(c, "tiny")
    expected = _expected_keys(TINY)
    assert {s: len(k) for s, k in expected.items()}["rto"] == 1
    for stage, keys in expected.items():
        assert keys <= set(store.keys(stage)), stage
        for key in keys:
            assert store.lookup(stage, key).status == "hit", (stage, key)
        # only committed generations are left
        for key, gens in store.generations(stage).items():
            assert len(gens) == 1, (stage, key, gens)

    # the same sweep locally (local cluster, local store, a temporary Prefect server) gives
    # the same summary, and the command ends promptly after it
    local = c.base / "local"
    env = _clean_env(local, ILCIRL_DATA_DIR=str(local / "data"))
    (local / "cwd").mkdir(parents=True)
    ran = run_cli(_sweep_cmd("--workers", "2")[1:], env, cwd=local / "cwd")
    (c.base / "sweep-local.log").write_text(ran.output)
    assert_exits_promptly(ran)
    out_local = ran.output
    output_local = Path(re.search(r"sweep \w+: (\S+) \(", out_local).group(1))  # type: ignore[union-attr]
    assert output_local.name == output.name  # the same sweep key
    for table in ("summary.parquet", "per_seed.parquet"):
        pd.testing.assert_frame_equal(
            pd.read_parquet(output / table), pd.read_parquet(output_local / table), check_exact=True
        )
    from tasks.store import ArtifactStore
    from tasks.store_diff import diff_stores

    local_store = ArtifactStore(local / "data" / "artifacts")
    for stage, keys in expected.items():
        assert set(local_store.keys(stage)) == keys
    # every artifact the same, but for wall-clock times: tables, agents, figures, metrics
    res = diff_stores(store, local_store, list(expected))
    compared = {(d.stage, d.key) for d in res.compared}
    assert compared == {(s, k) for s, keys in expected.items() for k in keys}
    assert res.same, [(d.stage, d.key[:12], d.differences) for d in res.compared]

    # MLflow (the server's own store): the sweep run and its 8 children, all finished
    from mlflow.tracking import MlflowClient

    client = MlflowClient(c.mlflow)
    parent = client.get_run(run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["kind"] == "sweep"
    children = client.search_runs(
        [parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{run_id}'"
    )
    assert len(children) == 8 and {r.info.status for r in children} == {"FINISHED"}
    assert {r.data.tags["artifact_path"][:5] for r in children} == {"s3://"}
    assert "summary.parquet" in {a.path for a in client.list_artifacts(run_id)}
    # Prefect (the server): the flow run and its 22 stage task runs, all completed
    end = time.monotonic() + 60  # task runs are recorded from their events, asynchronously
    flows, tasks = _prefect_runs(c.prefect)
    while time.monotonic() < end and (
        len(tasks) < 22 or {t["state_type"] for t in tasks} != {"COMPLETED"}
    ):
        time.sleep(1)
        flows, tasks = _prefect_runs(c.prefect)
    assert [f["state_type"] for f in flows] == ["COMPLETED"]
    assert len(tasks) == 2 + 4 * 5 and {t["state_type"] for t in tasks} == {"COMPLETED"}


# one end-to-end scenario
def test_a_worker_killed_mid_sweep_leaves_no_partial_artifact_and_a_rerun_completes(
    cluster: Cluster,
):
    c = cluster
    c.wait_workers(2)
    overrides = (*TINY, "online.episodes=3")  # online, baseline, compare compute again
    store = _store(c, "tiny")
    submit = c.base / "submit-kill"
    env = c.submit_env(submit, "tiny")
    (submit / "cwd").mkdir(parents=True)
    log = (c.base / "sweep-killed.log").open("w")
    proc = subprocess.Popen(
        _sweep_cmd("--address", c.scheduler, overrides=overrides),
        env=env,
        cwd=submit / "cwd",
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    victim = None
    try:
        seen: dict[str, str] = {}
        end = time.monotonic() + 600
        while victim is None and time.monotonic() < end and proc.poll() is None:
            leases = {
                o["Key"]: o["ETag"]
                for o in store._list(store.loc.prefix + "/")
                if o["Key"].endswith(".lock")
                and o["Key"].split("/")[-2] in ("pretrain", "online", "baseline")
            }
            for key in leases:
                if seen.get(key) is not None:  # held across two looks: computing
                    body = json.loads(store._get(key) or b"{}")
                    victim = (key, int(body["owner"].split(":")[1]))
                    break
            seen = {k: v for k, v in leases.items()}
            time.sleep(0.3)
        assert victim is not None, "no stage was seen computing"
        os.kill(victim[1], signal.SIGKILL)  # the worker process, mid-computation
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    # nothing partial is visible: every key the store lists verifies
    fresh = _store(c, "tiny")
    for stage in fresh.stages():
        for key in fresh.keys(stage):
            assert fresh.lookup(stage, key).status == "hit", (stage, key)
    # the nanny restarts the killed worker; the rerun completes and commits every key
    c.wait_workers(2)
    _run(
        _sweep_cmd("--address", c.scheduler, overrides=overrides),
        env,
        submit / "cwd",
        c.base / "sweep-rerun.log",
    )
    fresh = _store(c, "tiny")
    for stage, keys in _expected_keys(overrides).items():
        for key in keys:
            assert fresh.lookup(stage, key).status == "hit", (stage, key)
        for key, gens in fresh.generations(stage).items():
            assert len(gens) == 1, (stage, key, gens)  # no uncommitted generation is left
    stage, key = victim[0].split("/")[-2], victim[0].split("/")[-1].removesuffix(".lock")
    assert fresh.lookup(stage, key).status == "hit"
    for worker in c.workers:
        assert _local_files(worker) == [], worker
