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
from tasks._run import run_stage
from tasks._stage import StageSpec
from tasks.store import (
    ArtifactStore,
    CorruptArtifactError,
    compute_key,
    jsonable,
    parquet_provenance,
)
from tasks.store_diff import StoreDiff, diff_stores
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
    folder = store.folder(manifest)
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
    assert str(store.folder(manifest)) in found.reason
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
    assert not store.path("demo", "f" * 64).exists()
    leftovers = [p for p in (tmp_path / "demo").rglob("*") if p.is_file()]
    assert leftovers == []


def test_rewrite_replaces_the_artifact_atomically(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    key = "1" * 64
    _write(store, key)
    out = _output(7)
    manifest = _write(store, key, out)
    assert store.lookup("demo", key).manifest == manifest
    assert manifest["files"]["traj.parquet"]["rows"] == 7
    # the older generation is gone: this process committed a newer one, nobody else read it
    assert [p.name for p in (tmp_path / "demo" / ".gen").iterdir()] == [store.folder(manifest).name]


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
#: file the slow stage appends to each time it computes (set before the processes fork)
MARKER: list[Path] = []


def _slow_compute(cfg, upstream, progress) -> StageOutput:
    with MARKER[0].open("a") as fh:
        fh.write("computed\n")
    time.sleep(1.0)  # long enough for the other process to arrive and wait on the lock
    return _output()


SLOW = StageSpec(name="slow", version=1, reads=("seed",), compute=_slow_compute)


def _worker(root: str, queue: mp.Queue) -> None:
    cfg = load_config(QUICK)
    run = run_stage(SLOW, cfg, store=ArtifactStore(root), progress=False)
    queue.put((run.source, run.manifest))


def test_two_processes_same_key_compute_once(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    marker = tmp_path / "marker.txt"
    MARKER[:] = [marker]
    procs = [ctx.Process(target=_worker, args=(str(tmp_path / "store"), queue)) for _ in "ab"]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert marker.read_text() == "computed\n"
    assert sorted(source for source, _ in results) == ["computed", "store"]
    assert results[0][1] == results[1][1]
    key = results[0][1]["key"]
    assert ArtifactStore(tmp_path / "store").lookup("slow", key).status == "hit"


# ------------------------------------------------------------- damaged manifests, no trust
def _manifest_path(store: ArtifactStore, manifest: dict) -> Path:
    return store.folder(manifest) / "manifest.json"


def test_an_edited_but_valid_manifest_is_corrupt(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    key = "3" * 64
    manifest = _write(store, key)
    path = _manifest_path(store, manifest)
    text = path.read_text()
    edited = text.replace('"final": 0.0', '"final": 0.5')
    assert edited != text
    path.write_text(edited)
    json.loads(path.read_text())  # still valid JSON
    found = store.lookup("demo", key)
    assert found.status == "corrupt"
    assert str(path) in found.reason and "altered" in found.reason
    # a manifest held in memory that was edited is refused on read, too
    with pytest.raises(CorruptArtifactError, match="own checksum"):
        store.load_tables({**manifest, "metrics": {"final": 0.5}})


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b'{"stage": "demo"\xff}', "UnicodeDecodeError"),
        (b"[1, 2]", "does not hold a JSON object"),
        (b'{"format": 2}', "lacks or mistypes"),
        (b"", "JSONDecodeError"),
    ],
)
def test_an_unreadable_manifest_is_corrupt_and_named(
    tmp_path: Path, content: bytes, needle: str
) -> None:
    store = ArtifactStore(tmp_path)
    key = "4" * 64
    path = _manifest_path(store, _write(store, key))
    path.write_bytes(content)
    found = store.lookup("demo", key)
    assert found.status == "corrupt"
    assert str(path) in found.reason and needle in found.reason
    assert [p.name for p in store.clean("demo")] == []  # the committed one is kept for repair


def test_a_manifest_of_the_older_format_is_not_trusted(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    key = "5" * 64
    path = _manifest_path(store, _write(store, key))
    old = json.loads(path.read_text())
    old.pop("manifest_sha256")
    old["format"] = 1
    path.write_text(json.dumps(old))
    assert "manifest format 1" in store.lookup("demo", key).reason


# ------------------------------------------------ generations: a refresh never breaks a reader
def _reader(root: str, key: str, ready, go, queue: mp.Queue) -> None:
    store = ArtifactStore(root)
    found = store.lookup("demo", key)  # pins the generation it found
    ready.set()
    go.wait(30)
    queue.put(len(store.load_tables(found.manifest)["traj"]))


def test_refresh_while_another_process_reads(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    store = ArtifactStore(tmp_path)
    key = "6" * 64
    first = _write(store, key, _output(5))
    ready, go, queue = ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_reader, args=(str(tmp_path), key, ready, go, queue))
    proc.start()
    assert ready.wait(30)
    # this process drops its own pin on the first generation, as a separate refresher would
    from tasks import _locks

    _locks.unpin(store.folder(first) / "manifest.json")
    second = _write(store, key, _output(7))  # the refresh: a new generation
    assert store.folder(second) != store.folder(first)
    assert store.folder(first).exists()  # the reader pins it: kept
    go.set()
    assert queue.get(timeout=30) == 5  # the reader read the generation it had opened
    proc.join(30)
    assert proc.exitcode == 0
    assert store.lookup("demo", key).manifest == second
    removed = store.clean("demo")  # the reader is gone: its generation can go
    assert removed == [store.folder(first)]
    assert [len(t) for t in store.load_tables(second).values()] == [7]


def test_a_removed_generation_is_explained_to_its_reader(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    key = "7" * 64
    first = _write(store, key)
    from tasks import _locks

    _locks.unpin(store.folder(first) / "manifest.json")
    _write(store, key, _output(7))
    assert not store.folder(first).exists()
    with pytest.raises(CorruptArtifactError, match="the artifact was refreshed"):
        store.load_tables(first)


# ---------------------------------------------------------------- leftovers, full or RO disk
def test_temporary_folders_of_dead_writers_are_removed(tmp_path: Path) -> None:
    from tasks._locks import DirLock

    store = ArtifactStore(tmp_path)
    _write(store, "8" * 64)
    dead = tmp_path / "demo" / ".tmp" / f"{'9' * 64}.deadbeef"
    dead.mkdir()
    (dead / "traj.parquet").write_bytes(b"half")
    live = tmp_path / "demo" / ".tmp" / f"{'9' * 64}.cafecafe"
    live.mkdir()
    ctx = mp.get_context("fork")
    ready, stop = ctx.Event(), ctx.Event()

    def hold() -> None:
        lock = DirLock(live)  # a writer still at work in another process
        ready.set()
        stop.wait(30)
        lock.release()

    proc = ctx.Process(target=hold)
    proc.start()
    assert ready.wait(30)
    try:
        assert store.clean() == [dead]
        assert live.exists()
    finally:
        stop.set()
        proc.join(30)
    assert store.clean() == [live]


def test_disk_full_during_a_write_commits_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    import tasks.artifact as store_module
    from tasks.store import StoreWriteError

    store = ArtifactStore(tmp_path)
    key = "a" * 64
    first = _write(store, key)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store_module, "write_parquet", full)
    with pytest.raises(StoreWriteError, match="No space left on device; nothing was committed"):
        _write(store, key, _output(7))
    assert store.lookup("demo", key).manifest == first
    assert list((tmp_path / "demo" / ".tmp").iterdir()) == []


def test_an_unwritable_root_is_found_before_any_work(tmp_path: Path) -> None:
    from tasks.store import StoreWriteError

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(StoreWriteError, match=rf"{blocker}/artifacts is not writable"):
        ArtifactStore(blocker / "artifacts").check_writable()


# ------------------------------------------------------------- comparing two stores
def _timed_output(wall: float, x_last: float = 16.0) -> StageOutput:
    """:func:`_output` with wall-clock fields (a column, a metric, series rows) set to ``wall``."""
    out = _output()
    x = np.arange(5) ** 2.0
    x[-1] = x_last
    out.tables["traj"] = pd.DataFrame({"t": np.arange(5) * 0.1, "x": x, "wall_s": wall})
    out.metrics["train_wall_s"] = wall
    timing = pd.DataFrame(
        {"step": np.arange(5, dtype="int64"), "metric": "ppo/wall_s", "value": wall}
    )
    out.series = pd.concat([out.series, timing], ignore_index=True)
    return out


def _diff(tmp_path: Path, a: StageOutput, b: StageOutput) -> StoreDiff:
    sa, sb = ArtifactStore(tmp_path / "a"), ArtifactStore(tmp_path / "b")
    _write(sa, "c" * 64, a)
    _write(sb, "c" * 64, b)
    return diff_stores(sa, sb, ["demo"])


def test_diff_tells_identical_from_timing_only_from_different(tmp_path: Path) -> None:
    same = _diff(tmp_path / "1", _timed_output(1.0), _timed_output(1.0))
    assert [d.verdict for d in same.compared] == ["identical"] and same.same
    timing = _diff(tmp_path / "2", _timed_output(1.0), _timed_output(2.5))
    assert [d.verdict for d in timing.compared] == ["timing only"] and timing.same
    assert timing.compared[0].differences == []
    other = _diff(tmp_path / "3", _timed_output(1.0), _timed_output(2.5, x_last=16.5))
    (d,) = other.compared
    assert d.verdict == "different" and not other.same
    assert d.differences == ["traj.parquet: x (1 rows, max |Δ| 0.5)"]


def test_diff_names_blobs_metrics_and_files_that_differ(tmp_path: Path) -> None:
    b = _timed_output(1.0)
    b.blobs["agent.zip"] = b"other"
    b.metrics["final"] = 1.0
    b.summary["status"] = "other"
    b.tables["extra"] = pd.DataFrame({"y": [1.0]})
    (d,) = _diff(tmp_path, _timed_output(1.0), b).compared
    assert d.differences == [
        "metric final: 0.0 against 1.0",
        "summary status: ok against other",
        "extra.parquet: in one store only",
        "blobs/agent.zip: other bytes",
    ]


def test_diff_lists_keys_of_one_store_and_does_not_compare_damaged_ones(tmp_path: Path) -> None:
    sa, sb = ArtifactStore(tmp_path / "a"), ArtifactStore(tmp_path / "b")
    for key in ("d" * 64, "e" * 64):
        _write(sa, key)
    _write(sb, "d" * 64)
    _write(sb, "f" * 64)
    (sb.path("demo", "d" * 64) / "traj.parquet").write_bytes(b"damaged")
    res = diff_stores(sa, sb, ["demo", "absent"])
    assert res.compared == [] and not res.same
    assert res.only_a == [("demo", "e" * 64)] and res.only_b == [("demo", "f" * 64)]
    assert len(res.unreadable) == 1 and res.unreadable[0].startswith("demo dddddddddddd: b: ")
