"""Content-addressed artifact store: ``<root>/<stage>/<key>`` → its committed generation.

Layout of one stage's folder::

    <root>/<stage>/<key>                 symlink to the committed generation of the key
    <root>/<stage>/.gen/<key>.<gen>/     one generation, immutable once committed:
        manifest.json                    stage, key, config, upstream keys, code version,
                                         sha256 + size + rows per file, its own checksum
        <table>.parquet                  one per table; the config in the key-value metadata
        series.parquet                   long (step, metric, value) per batch / episode
        blobs/<name>                     binary outputs (e.g. an SB3 agent zip)
        figures/<name>.png               figures rendered when the artifact was computed
    <root>/<stage>/.tmp/<key>.<id>/      a write in progress (its writer holds a lock on it)
    <root>/<stage>/<key>.lock            fcntl lock: one process computes a key, others wait

A write fills a temporary folder, renames it to a new generation and then swaps the
symlink, so a reader never sees a half-written artifact. A generation is never changed
after it is committed: a refresh commits a new one, and a reader keeps the one it opened
(a process pins every generation it reads, and pinned generations are never removed).
Reads verify the manifest against its own checksum and every file against the manifest;
anything missing, unreadable or different is reported as corrupt, to be recomputed, never
used. Which store a URL names (this one or the object store): :mod:`tasks.store_url`.

Longer than ~400 lines because it is one cohesive class, the store interface on a folder:
its methods share the layout, the locks and the pins.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import logging
import os
import shutil
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pandas as pd
import pyarrow.parquet as pq

from ilcirl_core.stages import StageOutput
from tasks import _locks
from tasks._locks import DirLock, file_lock
from tasks.artifact import (
    GENERATION_PATTERN,
    KEY_PATTERN,
    MANIFEST,
    MANIFEST_FORMAT,
    SERIES,
    CorruptArtifactError,
    Manifest,
    StoreWriteError,
    build_manifest,
    check_manifest_checksum,
    check_name,
    check_output_names,
    compute_key,
    jsonable,
    manifest_checksum,
    parquet_provenance,
    provenance_metadata,
    read_manifest,
    sha256_file,
    verify_file,
    write_files,
    write_manifest,
)

log = logging.getLogger("ilcirl.store")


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
        Folder holding the ``<stage>/`` folders; created on first write.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    def __repr__(self) -> str:
        return f"ArtifactStore({str(self.root)!r})"

    # ------------------------------------------------------------------------ paths, lock
    def path(self, stage: str, key: str) -> Path:
        """The key's entry: a symlink to its committed generation (it may not exist)."""
        check_name("stage", stage)
        if not KEY_PATTERN.match(key):
            raise ValueError(f"artifact key {key!r} is not 64 lowercase hex digits")
        return self.root / stage / key

    def location(self, manifest: Manifest) -> str:
        """Where the files of ``manifest`` are: its generation folder, as a string."""
        return str(self.folder(manifest))

    def folder(self, manifest: Manifest) -> Path:
        """The generation folder holding the files of ``manifest``."""
        stage, key, gen = manifest["stage"], manifest["key"], str(manifest.get("generation"))
        if not GENERATION_PATTERN.match(gen):
            raise CorruptArtifactError(f"manifest of {stage}/{key[:12]} names no generation")
        return self.path(stage, key).parent / ".gen" / f"{key}.{gen}"

    def lock(self, stage: str, key: str) -> contextlib.AbstractContextManager[None]:
        """Exclusive inter-process lock on one key (``fcntl.flock`` on ``<key>.lock``).

        A second process asking for the same key blocks until the first releases it, then
        finds the committed artifact. Lock files are left in place on purpose: deleting
        them would let two processes hold "the" lock on different inodes.
        """
        return file_lock(self.path(stage, key).with_suffix(".lock"), f"{stage}/{key[:12]}")

    # ------------------------------------------------------------------------------- read
    def lookup(self, stage: str, key: str) -> Lookup:
        """Find, verify and pin the committed generation of ``stage``/``key``.

        The manifest must match its own checksum and every file its manifest entry (size
        and SHA-256). On a hit this process pins the generation: it stays readable here
        even if another process commits a newer one.
        """
        entry = self.path(stage, key)
        if not os.path.lexists(entry):
            return Lookup("missing")
        if not entry.is_symlink():
            return Lookup("corrupt", reason=f"{entry} is not a committed generation")
        mpath = entry.resolve() / MANIFEST
        if mpath.exists() and not _locks.pin(mpath):
            return Lookup("corrupt", reason=f"{mpath} is being removed by another process")
        problem = self._verify(stage, key, mpath)
        if isinstance(problem, str):
            _locks.unpin(mpath)
            return Lookup("corrupt", reason=problem)
        return Lookup("hit", problem)

    def _verify(self, stage: str, key: str, mpath: Path) -> Manifest | str:
        """The verified manifest at ``mpath``, or what is wrong with it or its files."""
        manifest, problem = read_manifest(mpath)
        if manifest is None:
            return problem
        if manifest["stage"] != stage or manifest["key"] != key:
            return f"{mpath} names another artifact"
        try:
            if self.folder(manifest) != mpath.parent:
                return f"{mpath} names another generation"
        except CorruptArtifactError as err:
            return f"{mpath}: {err}"
        for rel, info in manifest["files"].items():
            problem = verify_file(mpath.parent / rel, info)
            if problem:
                return problem
        return manifest

    def load_tables(self, manifest: Manifest) -> dict[str, pd.DataFrame]:
        """The stage's tables, each file checked against ``manifest`` before it is parsed.

        Raises
        ------
        CorruptArtifactError
            If the manifest or a file is missing or differs from what was committed.
        """
        return {name: self.read_table(manifest, f"{name}.parquet") for name in manifest["tables"]}

    def load_series(self, manifest: Manifest) -> pd.DataFrame:
        """The long ``(step, metric, value)`` series table of the artifact."""
        return self.read_table(manifest, f"{SERIES}.parquet")

    def load_blob(self, manifest: Manifest, name: str) -> bytes:
        """A binary output of the artifact, checked against ``manifest``."""
        return self.read_file(manifest, f"blobs/{name}")

    def file_paths(self, manifest: Manifest, prefix: str = "") -> list[Path]:
        """Absolute paths of the artifact's files whose relative path starts with ``prefix``."""
        folder = self.folder(manifest)
        return [folder / rel for rel in sorted(manifest["files"]) if rel.startswith(prefix)]

    def read_file(self, manifest: Manifest, rel: str) -> bytes:
        """The bytes of one file of the artifact, checked against ``manifest``.

        Raises
        ------
        CorruptArtifactError
            If the manifest was altered, its generation is gone, or the file differs.
        KeyError
            If the artifact has no such file.
        """
        check_manifest_checksum(manifest)
        folder = self.folder(manifest)
        if not _locks.pin(folder / MANIFEST):
            raise CorruptArtifactError(
                f"generation {manifest['generation']} of {manifest['stage']}/"
                f"{manifest['key'][:12]} is gone: the artifact was refreshed (or repaired) "
                f"and this older generation removed before it was read here ({folder}); "
                "rerun to use the current one"
            )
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

    def read_table(self, manifest: Manifest, rel: str) -> pd.DataFrame:
        """One Parquet file of the artifact (``rel``), checked as :meth:`read_file` checks it."""
        data = self.read_file(manifest, rel)
        return pq.read_table(io.BytesIO(data)).to_pandas()

    # ------------------------------------------------------------------------------ write
    def write(  # long: its docstring; one commit, step by step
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
        """Commit a new generation of ``stage``/``key`` atomically; return its manifest.

        Files go to ``<stage>/.tmp/<key>.<id>/``; the manifest is written last, the folder
        renamed to ``<stage>/.gen/<key>.<generation>/`` and the key's symlink swapped to
        it. Older generations stay while any process pins them. On any error the temporary
        folder is removed and the committed generation, if any, is left as it was.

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

        Raises
        ------
        StoreWriteError
            If the disk is full or the folder cannot be written (nothing is committed).
        """
        # the steps below are the commit protocol (write, fsync, rename, swap, clean);
        # they stay in one function so that their order can be read in one place
        entry = self.path(stage, key)
        check_output_names(output, figures or {})
        gen = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        try:
            self.clean(stage)
            tmp = entry.parent / ".tmp" / f"{key}.{uuid.uuid4().hex[:8]}"
            tmp.mkdir(parents=True)
        except OSError as err:
            mapped = _write_error(stage, key, self.root, err)
            if mapped is None:
                raise
            raise mapped from err
        writer = DirLock(tmp)
        final = entry.parent / ".gen" / f"{key}.{gen}"
        folder = tmp
        try:
            meta = provenance_metadata(stage, key, version, config, upstream)
            files = write_files(tmp, output, figures or {}, meta)
            manifest = build_manifest(
                stage, key, gen, version, config, upstream, output, figures, files, extra
            )
            write_manifest(tmp / MANIFEST, manifest)
            final.parent.mkdir(exist_ok=True)
            tmp.rename(final)
            folder = final
            _locks.move_pin(tmp / MANIFEST, final / MANIFEST)
            _swap_link(entry, final)
        except BaseException as err:
            # the new generation was not committed: remove it, the old one stays current
            _locks.unpin(folder / MANIFEST)
            shutil.rmtree(folder, ignore_errors=True)
            mapped = _write_error(stage, key, self.root, err)
            if mapped is None:
                raise
            raise mapped from err
        finally:
            writer.release()
        # this process now reads the new generation: its pins on older ones of the key go,
        # and those are removed unless another process still reads them
        _locks.unpin_siblings(final / MANIFEST, f"{key}.")
        self.clean(stage)
        return manifest

    # ------------------------------------------------------------------- listing, cleaning
    def keys(self, stage: str) -> list[str]:
        """The keys with an entry (committed or damaged) for ``stage``."""
        folder = self.root / stage
        if not folder.is_dir():
            return []
        return sorted(p.name for p in folder.iterdir() if KEY_PATTERN.match(p.name))

    def history(self, stage: str) -> list[Manifest]:
        """The current manifests of ``stage`` that read back cleanly (for cost estimates)."""
        out = []
        for key in self.keys(stage):
            manifest, _ = read_manifest(self.path(stage, key) / MANIFEST)
            if manifest is not None:
                out.append(manifest)
        return out

    def clean(self, stage: str | None = None) -> list[Path]:
        """Remove what no process needs any more; return what was removed.

        That is: temporary folders whose writer is gone (a write killed midway), and
        generations that are no longer committed and that no running process pins (a
        process pins every generation it reads, and gives up its pins on a key's older
        generations when it commits a newer one).
        """
        stages = [stage] if stage else [p.name for p in _subdirs(self.root)]
        removed: list[Path] = []
        for name in stages:
            base = self.root / name
            for tmp in _subdirs(base / ".tmp"):
                if _locks.abandoned(tmp):
                    shutil.rmtree(tmp, ignore_errors=True)
                    removed.append(tmp)
            current = {p.resolve() for p in base.glob("*") if p.is_symlink()}
            for gen in _subdirs(base / ".gen"):
                if gen in current:
                    continue
                if not (gen / MANIFEST).exists() or _locks.removable(gen / MANIFEST):
                    shutil.rmtree(gen, ignore_errors=True)
                    removed.append(gen)
        for path in removed:
            log.info("removed %s (no process uses it any more)", path)
        return removed

    def check_writable(self) -> None:
        """Fail now, not after minutes, if the store's root cannot be written.

        Raises
        ------
        StoreWriteError
            Naming the folder and the cause.
        """
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".write-probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as err:
            raise StoreWriteError(
                f"artifact store {self.root} is not writable ({err.strerror or err}); "
                "fix its permissions or point ILCIRL_ARTIFACT_ROOT / ILCIRL_DATA_DIR elsewhere"
            ) from None


def _subdirs(folder: Path) -> list[Path]:
    try:
        return sorted(p for p in folder.iterdir() if p.is_dir() and not p.is_symlink())
    except OSError:
        return []


def _swap_link(entry: Path, target: Path) -> None:
    """Point ``entry`` at ``target`` atomically (a folder of an older layout is moved aside)."""
    if entry.is_dir() and not entry.is_symlink():
        entry.rename(target.parent / f"{entry.name}.moved-{uuid.uuid4().hex[:8]}")
    link = entry.parent / f".{entry.name}.link-{uuid.uuid4().hex[:8]}"
    os.symlink(os.path.relpath(target, entry.parent), link)
    os.replace(link, entry)


def _write_error(stage: str, key: str, root: Path, err: BaseException) -> Exception | None:
    """A :class:`StoreWriteError` for a full or unwritable disk; ``None`` for anything else."""
    full_or_denied = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM)
    if isinstance(err, OSError) and err.errno in full_or_denied:
        return StoreWriteError(
            f"cannot write artifact {stage}/{key[:12]} under {root}: {err.strerror}; nothing "
            "was committed (the store is unchanged). Free space or fix permissions, then rerun"
        )
    return None


__all__ = [
    "MANIFEST",
    "MANIFEST_FORMAT",
    "SERIES",
    "ArtifactStore",
    "CorruptArtifactError",
    "Lookup",
    "Manifest",
    "StoreWriteError",
    "compute_key",
    "file_lock",
    "jsonable",
    "manifest_checksum",
    "parquet_provenance",
    "read_manifest",
    "sha256_file",
]
