"""A fresh data folder's Prefect database: copied from this machine's migrated empty one.

The unit tests use a stand-in database with the three tables the checks read; Prefect's
real temporary server on two fresh data folders, the first migrating and keeping the
template, the second starting on its copy, is checked by the side-by-side pipeline test
of ``tests/test_flow.py``, which starts exactly those two.
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tasks.artifact import sha256_file
from tasks.prefect_server import (
    _is_empty_and_migrated,
    keep_template,
    remove_dead_partials,
    seed_database,
    sqlite_database,
)


def _stand_in(path: Path, *, runs: int = 0, wal: bool = False) -> Path:
    """A database shaped like Prefect's where the checks look (revision, blocks, runs)."""
    with sqlite3.connect(path) as con:
        if wal:
            con.execute("PRAGMA journal_mode=WAL")
        con.execute("CREATE TABLE alembic_version (version_num TEXT)")
        con.execute("INSERT INTO alembic_version VALUES ('27d8f4e1a6c9')")
        con.execute("CREATE TABLE block_type (id TEXT, name TEXT)")
        con.executemany("INSERT INTO block_type VALUES (?, ?)", [("1", "a"), ("2", "b")])
        con.execute("CREATE TABLE flow_run (id TEXT)")
        con.executemany("INSERT INTO flow_run VALUES (?)", [(str(i),) for i in range(runs)])
    return path


def _template(path: Path, **kw: int) -> Path:
    """A stand-in template with its SHA-256 kept beside it, as :func:`keep_template` does."""
    _stand_in(path, **kw)
    path.with_name(path.name + ".sha256").write_text(sha256_file(path) + "\n")
    return path


def _rows(db: Path) -> list[tuple]:
    with sqlite3.connect(db) as con:
        return con.execute("SELECT name FROM block_type ORDER BY id").fetchall()


def test_a_fresh_database_is_a_copy_of_an_intact_template(tmp_path: Path) -> None:
    template = _template(tmp_path / "template.db")
    db = tmp_path / "home" / "prefect.db"
    assert seed_database(db, template)
    assert db.read_bytes() == template.read_bytes()
    assert [p.name for p in db.parent.iterdir()] == ["prefect.db"]  # no partial copy left
    # an existing database is never replaced
    db.write_bytes(b"the user's database")
    assert not seed_database(db, template)
    assert db.read_bytes() == b"the user's database"


def test_a_copy_that_cannot_be_made_leaves_the_migration_to_the_server(tmp_path: Path) -> None:
    template = _template(tmp_path / "template.db")
    (tmp_path / "home").write_text("a file where the Prefect home should be")
    assert not seed_database(tmp_path / "home" / "prefect.db", template)
    assert _is_empty_and_migrated(template)  # an intact template is kept


@pytest.mark.parametrize(
    "damage",
    ["truncated", "not sqlite", "has a flow run", "no blocks", "a value changed", "schema bytes"],
)
def test_a_damaged_or_used_template_is_not_copied_and_is_removed(
    tmp_path: Path, damage: str
) -> None:
    template = _template(tmp_path / "template.db", runs=int(damage == "has a flow run"))
    raw = bytearray(template.read_bytes())
    if damage == "truncated":
        template.write_bytes(raw[:1500])
    elif damage == "not sqlite":
        template.write_bytes(b"x" * 4096)
    elif damage == "no blocks":
        with sqlite3.connect(template) as con:
            con.execute("DELETE FROM block_type")
    elif damage == "a value changed":  # the file stays a valid database: only the digest sees it
        i = raw.rindex(b"27d8f4e1a6c9")
        raw[i : i + 1] = b"3"
        template.write_bytes(bytes(raw))
        assert _is_empty_and_migrated(template)
    elif damage == "schema bytes":  # undecodable text in the schema (sqlite_master)
        i = raw.index(b"CREATE TABLE block_type")
        raw[i + 7 : i + 15] = b"\xbe\xef\xbe\xef\xbe\xef\xbe\xef"
        template.write_bytes(bytes(raw))
    db = tmp_path / "home" / "prefect.db"
    assert not seed_database(db, template)
    assert not db.exists() and not template.exists()
    assert not template.with_name(template.name + ".sha256").exists()


def test_only_the_default_database_in_prefects_home_is_seeded(tmp_path: Path) -> None:
    from prefect.settings import PREFECT_API_DATABASE_CONNECTION_URL, temporary_settings

    # Prefect's default database, even after a test of this process set another one
    with temporary_settings(restore_defaults={PREFECT_API_DATABASE_CONNECTION_URL}):
        default = sqlite_database()
    assert default is not None and default.name == "prefect.db"
    other = f"sqlite+aiosqlite:///{tmp_path / 'shared.db'}"
    with temporary_settings({PREFECT_API_DATABASE_CONNECTION_URL: other}):
        assert sqlite_database() is None


def _dead_and_live_pids() -> tuple[int, subprocess.Popen]:
    """The id of a process that has ended, and a process that runs (stop it after)."""
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    return ended.pid, subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])


def test_copies_left_by_killed_processes_are_removed_and_others_kept(tmp_path: Path) -> None:
    (tmp_path / "cache").mkdir()
    template = _template(tmp_path / "cache" / "template.db")
    home = tmp_path / "home"
    home.mkdir()
    dead, live = _dead_and_live_pids()
    try:
        # a run killed while it copied the template, and one copying now
        (home / f"prefect.db.{dead}.seed").write_bytes(b"half a copy")
        (home / f"prefect.db.{live.pid}.seed").write_bytes(b"being copied")
        (home / "prefect.db.notes.seed").write_text("not a copy of ours")
        assert seed_database(home / "prefect.db", template)
        names = sorted(p.name for p in home.iterdir())
        assert names == ["prefect.db", f"prefect.db.{live.pid}.seed", "prefect.db.notes.seed"]
        # the template's partial snapshot and its digest, likewise
        cache = template.parent
        for pid in (dead, live.pid):
            (cache / f"template.db.{pid}.part").write_bytes(b"x")
            (cache / f"template.db.{pid}.part.sha256").write_text("0" * 64)
        keep_template(_stand_in(tmp_path / "fresh.db"), template)
        assert sorted(p.name for p in cache.iterdir()) == [
            "template.db",
            f"template.db.{live.pid}.part",
            f"template.db.{live.pid}.part.sha256",
            "template.db.sha256",
        ]
        assert remove_dead_partials(cache, "template.db", "part") == []
    finally:
        live.kill()
        live.wait()
    assert remove_dead_partials(cache, "template.db", "part") == [
        cache / f"template.db.{live.pid}.part"
    ]


def test_a_template_under_a_folder_with_uri_characters_is_used(tmp_path: Path) -> None:
    (tmp_path / "a #1 %41 ?x").mkdir()
    template = _template(tmp_path / "a #1 %41 ?x" / "template.db")
    assert seed_database(tmp_path / "home" / "prefect.db", template)


def test_the_template_is_one_consistent_file_of_the_migrated_database(tmp_path: Path) -> None:
    db = _stand_in(tmp_path / "prefect.db", wal=True)
    template = tmp_path / "cache" / "empty.db"
    keep_template(db, template)
    assert _is_empty_and_migrated(template) and _rows(template) == _rows(db)
    # one self-contained file (no -wal) and its digest
    assert sorted(p.name for p in template.parent.iterdir()) == ["empty.db", "empty.db.sha256"]
    assert seed_database(tmp_path / "home" / "prefect.db", template)
    # a database that already holds a run is not kept
    used = _stand_in(tmp_path / "used.db", runs=1)
    keep_template(used, tmp_path / "cache2" / "empty.db")
    assert not (tmp_path / "cache2" / "empty.db").exists()
    assert list((tmp_path / "cache2").iterdir()) == []


def test_the_cache_folder_needs_no_home_directory(monkeypatch: pytest.MonkeyPatch) -> None:
    import pwd

    from tasks.settings import get_settings

    def no_entry(uid: int) -> None:
        raise KeyError(uid)

    for name in ("HOME", "XDG_CACHE_HOME", "ILCIRL_CACHE_DIR"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(pwd, "getpwuid", no_entry)
    s = get_settings()
    assert s.cache_dir == s.data_dir / "cache"
    monkeypatch.setenv("XDG_CACHE_HOME", "/somewhere/cache")
    assert get_settings().cache_dir == Path("/somewhere/cache/ilcirl")
