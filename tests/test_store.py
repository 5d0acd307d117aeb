"""The content-addressed artifact store: keys, atomic writes, verification, locking."""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ilcirl_core.config import load_config
from ilcirl_core.stages import StageOutput
from tasks._stage import StageSpec, run_stage
from tasks.store import (
    ArtifactStore,
    CorruptArtifactError,
    compute_key,
    jsonable,
    parquet_provenance,
)
from tests.conftest import QUICK

CONFIG = {"rto": {"tol": 1e-8}, "seed": 0}


def _output(n: int = 5) -> StageOutput:
    series = pd.DataFrame(
        {"step": np.arange(n, dtype="int64"), "metric": "loss", "value": np.linspace(1, 0, n)}
    )
    return StageOutput(
        tables={"traj": pd.DataFrame({"t": np.arange(n) * 0.1, "x": np.arange(n) ** 2.0})},
        metrics={"final": 0.0, "bad": float("nan")},
        series=series,
        blobs={"agent.zip": b"\x00\x01binary"},
        summary={"status": "ok", "n": np.int64(n)},
    )


def _write(store: ArtifactStore, key: str, out: StageOutput | None = None) -> dict:
    return store.write(
        "demo", key, out or _output(), version=1, config=CONFIG, upstream={"up": "a" * 64}
    )


def test_key_depends_on_each_input_and_not_on_order() -> None:
    base = compute_key("rto", 1, CONFIG, {"a": "1", "b": "2"})
    assert len(base) == 64
    assert base == compute_key("rto", 1, {"seed": 0, "rto": {"tol": 1e-8}}, {"b": "2", "a": "1"})
    variants = [
        compute_key("ltv", 1, CONFIG, {"a": "1", "b": "2"}),
        compute_key("rto", 2, CONFIG, {"a": "1", "b": "2"}),
        compute_key("rto", 1, {**CONFIG, "seed": 1}, {"a": "1", "b": "2"}),
        compute_key("rto", 1, CONFIG, {"a": "1", "b": "3"}),
    ]
    assert len({base, *variants}) == 5


def test_write_then_lookup_round_trips_tables_series_blobs(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    key = "b" * 64
    manifest = _write(store, key)
    found = store.lookup("demo", key)
    assert found.status == "hit"
    assert found.manifest == manifest
    assert manifest["files"]["traj.parquet"]["rows"] == 5
    assert manifest["metrics"] == {"final": 0.0, "bad": None}  # non-finite -> null in JSON
    assert manifest["summary"] == {"status": "ok", "n": 5}
    pd.testing.assert_frame_equal(store.load_tables(manifest)["traj"], _output().tables["traj"])
    pd.testing.assert_frame_equal(store.load_series(manifest), _output().series)
    assert store.load_blob(manifest, "agent.zip") == b"\x00\x01binary"
    on_disk = json.loads((store.path("demo", key) / "manifest.json").read_text())
    assert on_disk == manifest


def test_parquet_files_carry_their_provenance(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    _write(store, "c" * 64)
    prov = parquet_provenance(store.path("demo", "c" * 64) / "traj.parquet")
    assert prov == {
        "stage": "demo",
        "key": "c" * 64,
        "version": "1",
        "config": CONFIG,
        "upstream": {"up": "a" * 64},
    }


@pytest.mark.parametrize("damage", ["truncate", "flip_byte", "delete_file", "delete_manifest"])
def test_lookup_reports_damaged_artifacts_as_corrupt(tmp_path: Path, damage: str) -> None:
    store = ArtifactStore(tmp_path)
    key = "d" * 64
    manifest = _write(store, key)
    folder = store.path("demo", key)
    target = folder / "traj.parquet"
    data = target.read_bytes()
    if damage == "truncate":
        target.write_bytes(data[: len(data) // 2])
    elif damage == "flip_byte":
        target.write_bytes(data[:10] + bytes([data[10] ^ 0xFF]) + data[11:])
    elif damage == "delete_file":
        target.unlink()
    else:
        (folder / "manifest.json").unlink()
    found = store.lookup("demo", key)
    assert found.status == "corrupt"
    assert found.manifest is None
    assert str(folder) in found.reason
    if damage != "delete_manifest":
        with pytest.raises(CorruptArtifactError, match=r"traj\.parquet"):
            store.load_tables(manifest)


def test_missing_key_is_missing(tmp_path: Path) -> None:
    assert ArtifactStore(tmp_path).lookup("demo", "e" * 64).status == "missing"


def test_failed_write_leaves_nothing_behind(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    bad = _output()
    # pyarrow cannot convert a column mixing ints and dicts: the write fails midway
    bad.tables["zz_bad"] = pd.DataFrame({"x": [1, {"a": 2}]})
    with pytest.raises(Exception, match=r"(?i)convert|type"):
        _write(store, "f" * 64, bad)
    assert list((tmp_path / "demo").iterdir()) == []


def test_rewrite_replaces_the_artifact_atomically(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    key = "1" * 64
    _write(store, key)
    out = _output(7)
    manifest = _write(store, key, out)
    assert store.lookup("demo", key).manifest == manifest
    assert manifest["files"]["traj.parquet"]["rows"] == 7
    assert sorted(p.name for p in (tmp_path / "demo").iterdir()) == [key]


def test_bad_names_are_refused_with_the_name() -> None:
    store = ArtifactStore("/nonexistent")
    with pytest.raises(ValueError, match="not 64 lowercase hex"):
        store.path("demo", "xyz")
    with pytest.raises(ValueError, match=r"'\.\./evil'"):
        store.path("../evil", "a" * 64)
    out = _output()
    out.tables["series"] = out.series
    with pytest.raises(ValueError, match="reserved"):
        store.write("demo", "2" * 64, out, version=1, config={}, upstream={})


def test_jsonable_unwraps_numpy_and_drops_non_finite() -> None:
    assert jsonable({"a": np.float64(1.5), "b": [np.int32(2), float("inf")], 3: None}) == {
        "a": 1.5,
        "b": [2, None],
        "3": None,
    }


# ------------------------------------------------------------------ two processes, one key
def _slow_compute(cfg, upstream, progress) -> StageOutput:
    marker = Path(cfg.name)  # the test passes the marker file's path as the config name
    with marker.open("a") as fh:
        fh.write("computed\n")
    time.sleep(1.0)  # long enough for the other process to arrive and wait on the lock
    return _output()


SLOW = StageSpec(name="slow", version=1, reads=("name",), compute=_slow_compute)


def _worker(root: str, marker: str, queue: mp.Queue) -> None:
    cfg = load_config(QUICK, [f"name={marker}"])
    run = run_stage(SLOW, cfg, store=ArtifactStore(root), progress=False)
    queue.put((run.source, run.manifest))


def test_two_processes_same_key_compute_once(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    marker = str(tmp_path / "marker.txt")
    procs = [
        ctx.Process(target=_worker, args=(str(tmp_path / "store"), marker, queue)) for _ in "ab"
    ]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert Path(marker).read_text() == "computed\n"
    assert sorted(source for source, _ in results) == ["computed", "store"]
    assert results[0][1] == results[1][1]
    key = results[0][1]["key"]
    assert ArtifactStore(tmp_path / "store").lookup("slow", key).status == "hit"
