"""The artifact store on an S3-compatible server (moto's, on loopback), and the store URL."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

from ilcirl_core.stages import StageOutput
from tasks.artifact import CorruptArtifactError
from tasks.objstore import ObjectStore
from tasks.s3 import StoreUrlError, parse_s3_url
from tasks.s3lease import Lease
from tasks.settings import Settings
from tasks.store import ArtifactStore
from tasks.store_url import open_store

KEY = "c" * 64


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """moto's S3 server on a free loopback port, for this module."""
    pytest.importorskip("moto")
    from moto.server import ThreadedMotoServer

    mp = pytest.MonkeyPatch()
    for name, value in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }.items():
        mp.setenv(name, value)
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()
        mp.undo()


@pytest.fixture
def store(endpoint: str, request: pytest.FixtureRequest) -> ObjectStore:
    bucket = f"b{abs(hash(request.node.name)) % 10**8}"
    st = ObjectStore(f"s3://{bucket}/arts?endpoint={endpoint}&lease=3&grace=0")
    st.client.create_bucket(Bucket=bucket)
    return st


def _output(x: float = 1.0) -> StageOutput:
    return StageOutput(
        tables={"t": pd.DataFrame({"x": [x, 2.0]})},
        series=pd.DataFrame({"step": [0], "metric": ["m"], "value": [x]}),
        blobs={"agent.zip": b"agent-bytes"},
        metrics={"m": x},
    )


def _write(st: ObjectStore, x: float = 1.0) -> dict:
    with st.lock("demo", KEY):
        return st.write("demo", KEY, _output(x), version=1, config={"a": 1}, upstream={})


def test_a_written_artifact_reads_back_verified(store: ObjectStore) -> None:
    assert store.lookup("demo", KEY).status == "missing"
    manifest = _write(store)
    fresh = ObjectStore(store.url)  # another process: nothing cached
    found = fresh.lookup("demo", KEY)
    assert found.status == "hit" and found.manifest == manifest
    assert fresh.load_tables(manifest)["t"]["x"].tolist() == [1.0, 2.0]
    assert fresh.load_blob(manifest, "agent.zip") == b"agent-bytes"
    assert fresh.keys("demo") == [KEY] and fresh.stages() == ["demo"]
    assert store.location(manifest).startswith(f"{store.root}/demo/.gen/{KEY}.")
    # the local copies MLflow logs from are verified copies
    (blob,) = fresh.file_paths(manifest, "blobs/")
    assert blob.read_bytes() == b"agent-bytes"
    assert (fresh.folder(manifest) / "manifest.json").is_file()


def test_an_altered_object_is_corrupt_never_used(store: ObjectStore) -> None:
    manifest = _write(store)
    gen = f"arts/demo/.gen/{KEY}.{manifest['generation']}/blobs/agent.zip"
    store.client.put_object(Bucket=store.loc.bucket, Key=gen, Body=b"agent-bytez")
    fresh = ObjectStore(store.url)
    found = fresh.lookup("demo", KEY)
    assert found.status == "corrupt" and "agent.zip sha256" in found.reason
    with pytest.raises(CorruptArtifactError, match=r"agent\.zip"):
        fresh.load_blob(manifest, "agent.zip")
    mkey = f"arts/demo/{KEY}/manifest.json"
    store.client.put_object(Bucket=store.loc.bucket, Key=mkey, Body=b"{not json")
    assert fresh.lookup("demo", KEY).status == "corrupt"


def test_files_without_a_manifest_are_absent_and_cleaned(store: ObjectStore) -> None:
    # a writer that died after its files and before its manifest
    prefix = f"arts/demo/.gen/{KEY}.20260101T000000-deadbeef/"
    store.client.put_object(Bucket=store.loc.bucket, Key=prefix + "t.parquet", Body=b"half")
    assert store.lookup("demo", KEY).status == "missing"
    assert store.keys("demo") == []
    removed = store.clean()
    assert removed == [f"{store.root}/demo/.gen/{KEY}.20260101T000000-deadbeef"]
    assert store.generations("demo") == {}


def test_a_refresh_replaces_the_generation_atomically(store: ObjectStore) -> None:
    first = _write(store, 1.0)
    second = _write(store, 5.0)
    assert store.lookup("demo", KEY).manifest == second
    # grace=0: the replaced generation is gone, and a reader holding it is told so
    assert store.generations("demo") == {KEY: [second["generation"]]}
    with pytest.raises(CorruptArtifactError, match="is gone"):
        ObjectStore(store.url).load_tables(first)


def test_the_lease_is_exclusive_and_a_dead_holder_is_taken_over(store: ObjectStore) -> None:
    obj = "arts/demo/x.lock"
    a = Lease(store.client, store.loc.bucket, obj, "a", ttl_s=3)
    b = Lease(store.client, store.loc.bucket, obj, "b", ttl_s=3)
    assert a.acquire(blocking=False)
    assert not b.acquire(blocking=False)
    time.sleep(4)  # a renews every second: still alive
    assert not b.acquire(blocking=False)
    a.release()
    assert b.acquire(blocking=False)
    # b dies: no renewal, no release
    b._stop.set()
    assert b._thread is not None
    b._thread.join()
    t0 = time.monotonic()
    c = Lease(store.client, store.loc.bucket, obj, "c", ttl_s=3)
    assert c.acquire(poll_s=0.2)
    assert 2 <= time.monotonic() - t0 < 10
    c.release()


def test_one_key_is_computed_by_one_writer_at_a_time(store: ObjectStore) -> None:
    inside: list[int] = []
    overlap: list[bool] = []

    def work(i: int) -> None:
        st = ObjectStore(store.url)
        with st.lock("demo", KEY):
            overlap.append(bool(inside))
            inside.append(i)
            time.sleep(0.5)
            inside.remove(i)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert overlap == [False, False, False]


def test_store_urls(tmp_path: Path) -> None:
    assert isinstance(open_store(tmp_path), ArtifactStore)
    assert open_store(f"file://{tmp_path}").root == tmp_path.resolve()
    loc = parse_s3_url("s3://bk/a/b/?endpoint=http://h:9000&region=eu-west-1&lease=30&grace=0")
    assert (loc.bucket, loc.prefix, loc.endpoint, loc.region) == (
        "bk",
        "a/b",
        "http://h:9000",
        "eu-west-1",
    )
    assert (loc.lease_s, loc.grace_s, loc.root) == (30.0, 0.0, "s3://bk/a/b")
    with pytest.raises(StoreUrlError, match=r"scheme 'gs' is not supported; use a folder"):
        open_store("gs://bucket/x")
    with pytest.raises(StoreUrlError, match=r"unknown option\(s\) \['endpiont'\]"):
        parse_s3_url("s3://bk/x?endpiont=http://h")
    with pytest.raises(StoreUrlError, match="credentials do not go into the store URL"):
        parse_s3_url("s3://AKIA:secret@bk/x")
    with pytest.raises(StoreUrlError, match=r"lease='1' must be a number of seconds >= 3"):
        parse_s3_url("s3://bk/x?lease=1")


def test_an_unwritable_bucket_is_found_before_any_work(endpoint: str) -> None:
    from tasks.store import StoreWriteError

    with pytest.raises(StoreWriteError, match=r"ILCIRL_STORE_URL='s3://nobucket/x.*NoSuchBucket"):
        ObjectStore(f"s3://nobucket/x?endpoint={endpoint}").check_writable()


def test_the_setting_chooses_the_store(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from tasks._stage import default_store

    assert not Settings.from_env().store_explicit
    monkeypatch.setenv("ILCIRL_STORE_URL", str(tmp_path / "elsewhere"))
    s = Settings.from_env()
    assert s.store_explicit and s.store_url == str(tmp_path / "elsewhere")
    assert default_store().root == (tmp_path / "elsewhere").resolve()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow.example:5000")
    assert Settings.from_env().mlflow_artifact_location is None  # the server's own store


def test_a_remote_scheduler_refuses_servers_its_workers_cannot_reach(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from flows.remote import remote_problems
    from flows.sweep import SweepError, check_remote

    # the schedulers named here are made up: reaching one is the next test's matter
    monkeypatch.setattr("flows.remote.scheduler_problem", lambda address: None)
    s = Settings.from_env()  # temporary Prefect server, SQLite MLflow, default folder
    assert remote_problems("tcp://127.0.0.1:8786", s) == []
    problems = remote_problems("tcp://scheduler.cluster:8786", s)
    assert len(problems) == 3
    assert "PREFECT_API_URL is not set" in problems[0] and "prefect server start" in problems[0]
    assert "MLFLOW_TRACKING_URI='sqlite:///" in problems[1] and "--no-track" in problems[1]
    assert "ILCIRL_STORE_URL" in problems[2] and "s3://bucket/prefix" in problems[2]
    assert len(remote_problems("tcp://scheduler.cluster:8786", s, track=False)) == 2
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow.cluster:5000")
    monkeypatch.setenv("ILCIRL_STORE_URL", "s3://bk/x?endpoint=http://minio.cluster:9000")
    (only,) = remote_problems("tcp://10.1.2.3:8786", Settings.from_env())
    assert "PREFECT_API_URL='http://127.0.0.1:4200/api' is a loopback address" in only
    monkeypatch.setenv("PREFECT_API_URL", "http://prefect.cluster:4200/api")
    check_remote("tcp://10.1.2.3:8786")  # nothing to refuse
    monkeypatch.delenv("PREFECT_API_URL")
    with pytest.raises(SweepError, match="PREFECT_API_URL is not set"):
        check_remote("scheduler.cluster:8786")


def test_a_scheduler_that_does_not_answer_is_named_at_once() -> None:
    import socket
    import time

    from flows.remote import scheduler_problem
    from flows.sweep import SweepError, check_remote

    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        port = listening.getsockname()[1]
        assert scheduler_problem(f"tcp://127.0.0.1:{port}") is None
        assert scheduler_problem(f"127.0.0.1:{port}") is None
    t0 = time.monotonic()  # closed now: refused at once
    with pytest.raises(SweepError, match=rf"--address tcp://127.0.0.1:{port}: no Dask sched"):
        check_remote(f"tcp://127.0.0.1:{port}")
    assert time.monotonic() - t0 < 5
    for bad in ("notaurl", "tcp://host-without-port", "tcp://:8786"):
        assert "expected a Dask scheduler's address, tcp://HOST:PORT" in str(scheduler_problem(bad))
    assert scheduler_problem("inproc://192.168.1.2/1234/1") is None  # left to Dask
