"""Content-addressed artifact store: ``<root>/<stage>/<key>/`` with Parquet files + manifest.

Layout of one artifact::

    <root>/<stage>/<key>/
        manifest.json          commit marker, written last (stage, key, config, upstream
                               keys, stage code version, sha256 + size + rows per file, ...)
        <table>.parquet        one file per table of the stage; config in the key-value metadata
        series.parquet         long (step, metric, value) per-batch / per-episode metrics
        blobs/<name>           binary outputs (e.g. an SB3 agent zip)
        figures/<name>.png     figures rendered when the artifact was computed
    <root>/<stage>/<key>.lock  fcntl lock file: one process computes a key, others wait

Writes go to a hidden temporary folder beside the final one and are renamed into place, so
a reader never sees a half-written artifact. Reads verify every checksum; anything missing
or different is reported as corrupt and must be recomputed, never used.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import logging
import math
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ilcirl_core.config import canonical_json
from ilcirl_core.stages import StageOutput

log = logging.getLogger("ilcirl.store")

#: a manifest: the small JSON record of one artifact (what tasks return, never arrays)
Manifest = dict[str, Any]

MANIFEST = "manifest.json"
SERIES = "series"
MANIFEST_FORMAT = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_KEY = re.compile(r"^[0-9a-f]{64}$")


class CorruptArtifactError(RuntimeError):
    """An artifact's files do not match its manifest (missing, truncated or altered)."""


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def compute_key(
    stage: str, version: int, config: Mapping[str, Any], upstream: Mapping[str, str]
) -> str:
    """The content address of a stage's artifact.

    Parameters
    ----------
    stage
        Stage name, e.g. ``"rto"``.
    version
        Explicit stage code version; bump it when the stage's code changes its outputs.
    config
        JSON-ready config fields the stage reads (``cfg.section(*reads)``).
    upstream
        ``{upstream stage name: its artifact key}``.

    Returns
    -------
    str
        64 hex digits: SHA-256 of the canonical JSON of all four inputs.
    """
    payload = {
        "stage": stage,
        "version": int(version),
        "config": dict(config),
        "upstream": dict(sorted(upstream.items())),
    }
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON types: numpy scalars unwrapped, non-finite floats as ``None``."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item) and not isinstance(obj, str | bytes):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    return str(obj)


def _check_name(kind: str, name: str) -> None:
    if not _NAME.match(name):
        raise ValueError(
            f"{kind} name {name!r} is not a valid file name: use letters, digits, '_', '.', '-'"
        )


@dataclass(frozen=True)
class Lookup:
    """Result of looking a key up in the store.

    Attributes
    ----------
    status
        ``"hit"`` (verified), ``"missing"`` or ``"corrupt"``.
    manifest
        The verified manifest on a hit, else ``None``.
    reason
        What was wrong, for ``"corrupt"``.
    """

    status: Literal["hit", "missing", "corrupt"]
    manifest: Manifest | None = None
    reason: str = ""


class ArtifactStore:
    """Content-addressed store of stage artifacts under ``root``.

    Parameters
    ----------
    root
        Folder holding ``<stage>/<key>/`` artifacts; created on first write.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    def __repr__(self) -> str:
        return f"ArtifactStore({str(self.root)!r})"

    # ------------------------------------------------------------------------ paths, lock
    def path(self, stage: str, key: str) -> Path:
        """Folder of the artifact ``stage``/``key`` (it may not exist)."""
        _check_name("stage", stage)
        if not _KEY.match(key):
            raise ValueError(f"artifact key {key!r} is not 64 lowercase hex digits")
        return self.root / stage / key

    def lock(self, stage: str, key: str) -> contextlib.AbstractContextManager[None]:
        """Exclusive inter-process lock on one key (``fcntl.flock`` on ``<key>.lock``).

        A second process asking for the same key blocks until the first releases it, then
        finds the committed artifact. Lock files are left in place on purpose: deleting
        them would let two processes hold "the" lock on different inodes.
        """
        return file_lock(self.path(stage, key).with_suffix(".lock"), f"{stage}/{key[:12]}")

    # ------------------------------------------------------------------------------- read
    def lookup(self, stage: str, key: str) -> Lookup:
        """Find and verify an artifact: every file's size and SHA-256 against its manifest."""
        folder = self.path(stage, key)
        if not folder.exists():
            return Lookup("missing")
        mpath = folder / MANIFEST
        if not mpath.is_file():
            return Lookup("corrupt", reason=f"{mpath} is missing (uncommitted folder)")
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as err:
            return Lookup("corrupt", reason=f"{mpath} is unreadable: {err}")
        if manifest.get("stage") != stage or manifest.get("key") != key:
            return Lookup("corrupt", reason=f"{mpath} names another artifact")
        for rel, info in manifest.get("files", {}).items():
            problem = _verify_file(folder / rel, info)
            if problem:
                return Lookup("corrupt", reason=problem)
        return Lookup("hit", manifest)

    def load_tables(self, manifest: Manifest) -> dict[str, pd.DataFrame]:
        """The stage's tables, each file checked against ``manifest`` before it is parsed.

        Raises
        ------
        CorruptArtifactError
            If a file is missing or differs from the manifest.
        """
        return {
            name: self._read_parquet(manifest, f"{name}.parquet") for name in manifest["tables"]
        }

    def load_series(self, manifest: Manifest) -> pd.DataFrame:
        """The long ``(step, metric, value)`` series table of the artifact."""
        return self._read_parquet(manifest, f"{SERIES}.parquet")

    def load_blob(self, manifest: Manifest, name: str) -> bytes:
        """A binary output of the artifact, checked against ``manifest``."""
        return self._read_verified(manifest, f"blobs/{name}")

    def file_paths(self, manifest: Manifest, prefix: str = "") -> list[Path]:
        """Absolute paths of the artifact's files whose relative path starts with ``prefix``."""
        folder = self.path(manifest["stage"], manifest["key"])
        return [folder / rel for rel in sorted(manifest["files"]) if rel.startswith(prefix)]

    def _read_verified(self, manifest: Manifest, rel: str) -> bytes:
        folder = self.path(manifest["stage"], manifest["key"])
        info = manifest["files"].get(rel)
        if info is None:
            raise KeyError(f"{manifest['stage']}/{manifest['key'][:12]} has no file {rel!r}")
        path = folder / rel
        try:
            data = path.read_bytes()
        except OSError as err:
            raise CorruptArtifactError(f"{path} cannot be read: {err}") from err
        digest = hashlib.sha256(data).hexdigest()
        if len(data) != info["bytes"] or digest != info["sha256"]:
            raise CorruptArtifactError(
                f"{path} does not match its manifest (size {len(data)} vs {info['bytes']}, "
                f"sha256 {digest[:12]} vs {info['sha256'][:12]}); rerun the pipeline to recompute"
            )
        return data

    def _read_parquet(self, manifest: Manifest, rel: str) -> pd.DataFrame:
        data = self._read_verified(manifest, rel)
        return pq.read_table(io.BytesIO(data)).to_pandas()

    # ------------------------------------------------------------------------------ write
    def write(
        self,
        stage: str,
        key: str,
        output: StageOutput,
        *,
        version: int,
        config: Mapping[str, Any],
        upstream: Mapping[str, str],
        figures: Mapping[str, bytes] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> Manifest:
        """Write an artifact atomically and return its manifest.

        Files go to ``<stage>/.<key>.tmp-<uuid>/``; the manifest is written last and the
        folder renamed into place. An existing artifact of the same key (a refresh, or a
        corrupt one) is moved aside first and deleted after the rename. On any error the
        temporary folder is removed and nothing is left behind.

        Parameters
        ----------
        stage, key
            Where the artifact goes.
        output
            The stage's tables, series, blobs, metrics and summary.
        version, config, upstream
            The key's inputs, recorded in the manifest and each Parquet file's metadata.
        figures
            PNG bytes by name (``figures/<name>.png``).
        extra
            More JSON facts for the manifest (e.g. compute time, library versions).
        """
        final = self.path(stage, key)
        for name in output.tables:
            _check_name("table", name)
            if name == SERIES:
                raise ValueError(f"table name {SERIES!r} is reserved for the metric series")
        for name in [*output.blobs, *(figures or {})]:
            _check_name("blob/figure", name)
        meta = {
            b"ilcirl.stage": stage.encode(),
            b"ilcirl.key": key.encode(),
            b"ilcirl.version": str(int(version)).encode(),
            b"ilcirl.config": canonical_json(dict(config)).encode(),
            b"ilcirl.upstream": canonical_json(dict(upstream)).encode(),
        }
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".{key}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            files: dict[str, dict[str, Any]] = {}
            for name, df in {**output.tables, SERIES: output.series}.items():
                rel = f"{name}.parquet"
                files[rel] = _write_parquet(df, tmp / rel, meta)
            for sub, items in (("blobs", output.blobs), ("figures", figures or {})):
                for name, data in items.items():
                    rel = f"{sub}/{name}" if sub == "blobs" else f"{sub}/{name}.png"
                    (tmp / sub).mkdir(exist_ok=True)
                    (tmp / rel).write_bytes(data)
                    files[rel] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
            manifest: Manifest = jsonable(
                {
                    "format": MANIFEST_FORMAT,
                    "stage": stage,
                    "key": key,
                    "version": int(version),
                    "config": dict(config),
                    "upstream": dict(sorted(upstream.items())),
                    "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
                    "tables": list(output.tables),
                    "blobs": list(output.blobs),
                    "figures": list(figures or {}),
                    "files": files,
                    "metrics": dict(output.metrics),
                    "summary": dict(output.summary),
                    **dict(extra or {}),
                }
            )
            with (tmp / MANIFEST).open("w") as fh:
                json.dump(manifest, fh, indent=1, sort_keys=True)
                fh.flush()
                os.fsync(fh.fileno())
            old = None
            if final.exists():
                old = final.parent / f".{key}.old-{uuid.uuid4().hex[:8]}"
                final.rename(old)
            tmp.rename(final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return manifest

    # ---------------------------------------------------------------------------- listing
    def stages(self) -> list[str]:
        """Stage folders present in the store."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and _NAME.match(p.name))

    def keys(self, stage: str) -> list[str]:
        """Committed or not, the artifact keys present for ``stage``."""
        folder = self.root / stage
        if not folder.is_dir():
            return []
        return sorted(p.name for p in folder.iterdir() if p.is_dir() and _KEY.match(p.name))


@contextlib.contextmanager
def file_lock(path: Path, label: str) -> Iterator[None]:
    """Hold an exclusive ``fcntl.flock`` on ``path`` (created if needed) for the block.

    Logs when it has to wait for another process, and how long it waited.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s: another process holds the lock; waiting", label)
            t0 = time.monotonic()
            fcntl.flock(fh, fcntl.LOCK_EX)
            log.info("%s: lock acquired after %.1f s", label, time.monotonic() - t0)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _verify_file(path: Path, info: Mapping[str, Any]) -> str:
    if not path.is_file():
        return f"{path} is missing"
    size = path.stat().st_size
    if size != info.get("bytes"):
        return f"{path} has {size} bytes, manifest says {info.get('bytes')}"
    digest = sha256_file(path)
    if digest != info.get("sha256"):
        return f"{path} sha256 {digest[:12]}… differs from manifest {str(info.get('sha256'))[:12]}…"
    return ""


def _write_parquet(df: pd.DataFrame, path: Path, meta: dict[bytes, bytes]) -> dict[str, Any]:
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
    pq.write_table(table, path, compression="zstd")
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size, "rows": len(df)}


def parquet_provenance(path: str | Path) -> dict[str, Any]:
    """The provenance a Parquet file carries on its own (stage, key, version, config, upstream).

    Parameters
    ----------
    path
        A ``.parquet`` file written by :meth:`ArtifactStore.write`.
    """
    meta = pq.read_schema(path).metadata or {}
    out: dict[str, Any] = {}
    for field in ("stage", "key", "version", "config", "upstream"):
        raw = meta.get(f"ilcirl.{field}".encode())
        if raw is not None:
            text = raw.decode()
            out[field] = json.loads(text) if field in ("config", "upstream") else text
    return out
