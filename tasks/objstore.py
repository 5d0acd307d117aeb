"""The artifact store on an S3-compatible object store (``s3://bucket/prefix``).

Same guarantees as the local store (:mod:`tasks.store`), with objects instead of files::

    <prefix>/<stage>/<key>/manifest.json      the commit: names the key's current generation
    <prefix>/<stage>/.gen/<key>.<gen>/<rel>   the files of one generation (tables, series,
                                              blobs, figures); never changed once written
    <prefix>/<stage>/<key>.lock               the key's lease (who computes it)

- **Content-addressed keys**: the same :func:`tasks.artifact.compute_key`.
- **Checksums verified on read**: a lookup downloads the manifest and every file and checks
  them against the manifest's own checksum and its per-file size and SHA-256, exactly like
  the local store; verified bytes are kept in memory by their SHA-256 (immutable content).
- **Commits atomic for readers**: a write uploads every file under a new generation prefix,
  which nothing names yet, and publishes the key's ``manifest.json`` last, with one PUT
  (atomic on S3). An artifact without a manifest is absent; a generation no manifest names
  is invisible and removed by the clean-up.
- **A lock across machines**: a lease object per key (:class:`tasks.s3lease.Lease`).
- **Readers keep their generation**: no process can pin an object, so a generation that a
  newer commit replaced stays for a grace period (default one hour after the replacement)
  before the clean-up removes it; a reader that comes back later is told to rerun.

The URL and its options: :mod:`tasks.s3`.

Longer than ~400 lines because it is one cohesive class, the store interface on S3: its
methods share the client, the generation layout and the verified-bytes cache.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import logging
import os
import shutil
import socket
import tempfile
import time
import uuid
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq

from ilcirl_core.stages import StageOutput
from tasks.artifact import (
    GENERATION_PATTERN,
    KEY_PATTERN,
    MANIFEST,
    SERIES,
    CorruptArtifactError,
    Manifest,
    StoreWriteError,
    build_manifest,
    check_bytes,
    check_manifest_checksum,
    check_name,
    check_output_names,
    encode_files,
    manifest_bytes,
    parse_manifest,
    provenance_metadata,
)
from tasks.s3 import error_code, is_missing, make_client, parse_s3_url
from tasks.s3lease import Lease
from tasks.store import Lookup

log = logging.getLogger("ilcirl.store")

#: verified bytes kept in memory per store (by SHA-256; content never changes)
_CACHE_BYTES = 256 << 20


class ObjectStore:
    """Content-addressed store of stage artifacts in an S3-compatible object store.

    The same interface as :class:`tasks.store.ArtifactStore` (``lookup``, ``write``,
    ``load_tables``, ``read_file``, ``lock``, ``keys``, ``history``, ``clean``, ...).

    Parameters
    ----------
    url
        ``s3://bucket/prefix`` with optional options (see the module docstring).
    client
        A boto3 S3 client to use instead of one made from the URL.
    """

    def __init__(self, url: str, client: Any = None) -> None:
        self.url = url
        self.loc = parse_s3_url(url)
        self.root = self.loc.root
        self.client = client if client is not None else make_client(self.loc)
        self._held: set[str] = set()
        self._cache: OrderedDict[str, bytes] = OrderedDict()
        self._cached = 0
        self._mirror: Path | None = None

    def __repr__(self) -> str:
        return f"ObjectStore({self.root!r})"

    # ----------------------------------------------------------------------- object keys
    def _obj(self, *parts: str) -> str:
        return "/".join(p for p in (self.loc.prefix, *parts) if p)

    def _gen_prefix(self, stage: str, key: str, gen: str) -> str:
        return self._obj(stage, ".gen", f"{key}.{gen}") + "/"

    def path(self, stage: str, key: str) -> str:
        """The URL of the key's entry (its ``manifest.json`` is the commit)."""
        check_name("stage", stage)
        if not KEY_PATTERN.match(key):
            raise ValueError(f"artifact key {key!r} is not 64 lowercase hex digits")
        return f"{self.root}/{stage}/{key}"

    def location(self, manifest: Manifest) -> str:
        """The URL of the generation holding the files of ``manifest``."""
        stage, key, gen = manifest["stage"], manifest["key"], str(manifest.get("generation"))
        if not GENERATION_PATTERN.match(gen):
            raise CorruptArtifactError(f"manifest of {stage}/{key[:12]} names no generation")
        return f"{self.root}/{stage}/.gen/{key}.{gen}"

    # ----------------------------------------------------------------------- raw objects
    def _get(self, key: str) -> bytes | None:
        try:
            return bytes(self.client.get_object(Bucket=self.loc.bucket, Key=key)["Body"].read())
        except Exception as err:
            if is_missing(err):
                return None
            raise

    def _put(self, key: str, data: bytes) -> None:
        self.client.put_object(Bucket=self.loc.bucket, Key=key, Body=data)

    def _list(self, prefix: str, delimiter: str | None = None) -> Iterator[dict[str, Any]]:
        """Objects (or, with a delimiter, common prefixes as ``{"Prefix": ...}``)."""
        kwargs: dict[str, Any] = {"Bucket": self.loc.bucket, "Prefix": prefix}
        if delimiter:
            kwargs["Delimiter"] = delimiter
        for page in self.client.get_paginator("list_objects_v2").paginate(**kwargs):
            yield from page.get("CommonPrefixes", []) if delimiter else page.get("Contents", [])

    def _delete_prefix(self, prefix: str) -> int:
        keys = [o["Key"] for o in self._list(prefix)]
        for i in range(0, len(keys), 1000):
            chunk = [{"Key": k} for k in keys[i : i + 1000]]
            self.client.delete_objects(Bucket=self.loc.bucket, Delete={"Objects": chunk})
        return len(keys)

    def _remember(self, digest: str, data: bytes) -> None:
        if len(data) > _CACHE_BYTES // 4 or digest in self._cache:
            return
        self._cache[digest] = data
        self._cached += len(data)
        while self._cached > _CACHE_BYTES:
            _, old = self._cache.popitem(last=False)
            self._cached -= len(old)

    # ------------------------------------------------------------------------------ lock
    @contextlib.contextmanager
    def lock(self, stage: str, key: str) -> Iterator[None]:
        """Exclusive lease on one key, across machines (see :class:`Lease`)."""
        self.path(stage, key)
        name = f"{stage}/{key}"
        if name in self._held:  # already held by this store (re-entrant)
            yield
            return
        lease = Lease(
            self.client,
            self.loc.bucket,
            self._obj(stage, f"{key}.lock"),
            f"{stage}/{key[:12]}",
            self.loc.lease_s,
        )
        lease.acquire()
        self._held.add(name)
        try:
            yield
        finally:
            self._held.discard(name)
            lease.release()

    # ------------------------------------------------------------------------------ read
    def lookup(self, stage: str, key: str) -> Any:
        """Find and verify the committed generation of ``stage``/``key``.

        Returns
        -------
        tasks.store.Lookup
            ``hit`` with the verified manifest, ``missing`` (no manifest: nothing was
            committed) or ``corrupt`` with what is wrong.
        """
        where = f"{self.path(stage, key)}/{MANIFEST}"
        raw = self._get(self._obj(stage, key, MANIFEST))
        if raw is None:
            return Lookup("missing")
        manifest, problem = parse_manifest(raw, where)
        if manifest is None:
            return Lookup("corrupt", reason=problem)
        if manifest["stage"] != stage or manifest["key"] != key:
            return Lookup("corrupt", reason=f"{where} names another artifact")
        try:
            base = self.location(manifest)
        except CorruptArtifactError as err:
            return Lookup("corrupt", reason=f"{where}: {err}")
        for rel, info in manifest["files"].items():
            data = self._get(self._gen_prefix(stage, key, manifest["generation"]) + rel)
            if data is None:
                return Lookup("corrupt", reason=f"{base}/{rel} is missing")
            problem = check_bytes(f"{base}/{rel}", data, info)
            if problem:
                return Lookup("corrupt", reason=problem)
            self._remember(info["sha256"], data)
        return Lookup("hit", manifest)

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
        base = self.location(manifest)
        info = manifest["files"].get(rel)
        if info is None:
            raise KeyError(f"{manifest['stage']}/{manifest['key'][:12]} has no file {rel!r}")
        data = self._cache.get(str(info.get("sha256")))
        if data is None:
            data = self._get(
                self._gen_prefix(manifest["stage"], manifest["key"], manifest["generation"]) + rel
            )
            if data is None:
                raise CorruptArtifactError(
                    f"generation {manifest['generation']} of {manifest['stage']}/"
                    f"{manifest['key'][:12]} is gone: the artifact was refreshed (or repaired) "
                    f"and this older generation removed before it was read here ({base}); "
                    "rerun to use the current one"
                )
        problem = check_bytes(f"{base}/{rel}", data, info)
        if problem:
            raise CorruptArtifactError(f"{problem}; rerun the pipeline to recompute")
        self._remember(info["sha256"], data)
        return data

    def read_table(self, manifest: Manifest, rel: str) -> pd.DataFrame:
        """One Parquet file of the artifact (``rel``), checked as :meth:`read_file` checks it."""
        return pq.read_table(io.BytesIO(self.read_file(manifest, rel))).to_pandas()

    def load_tables(self, manifest: Manifest) -> dict[str, pd.DataFrame]:
        """The stage's tables, each checked against ``manifest`` before it is parsed."""
        return {n: self.read_table(manifest, f"{n}.parquet") for n in manifest["tables"]}

    def load_series(self, manifest: Manifest) -> pd.DataFrame:
        """The long ``(step, metric, value)`` series table of the artifact."""
        return self.read_table(manifest, f"{SERIES}.parquet")

    def load_blob(self, manifest: Manifest, name: str) -> bytes:
        """A binary output of the artifact, checked against ``manifest``."""
        return self.read_file(manifest, f"blobs/{name}")

    def folder(self, manifest: Manifest) -> Path:
        """A local, verified copy of the generation's manifest, for tools that need files.

        It lives in a temporary folder of this process, removed when the process ends;
        :meth:`file_paths` adds the files asked for.
        """
        if self._mirror is None:
            self._mirror = Path(tempfile.mkdtemp(prefix="ilcirl-s3-"))
            atexit.register(shutil.rmtree, self._mirror, True)
        stage, key, gen = manifest["stage"], manifest["key"], str(manifest["generation"])
        self.location(manifest)
        folder = self._mirror / stage / f"{key}.{gen}"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / MANIFEST).write_bytes(manifest_bytes(manifest))
        return folder

    def file_paths(self, manifest: Manifest, prefix: str = "") -> list[Path]:
        """Local verified copies of the files whose relative path starts with ``prefix``."""
        folder = self.folder(manifest)
        out = []
        for rel in sorted(manifest["files"]):
            if rel.startswith(prefix):
                path = folder / rel
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(self.read_file(manifest, rel))
                out.append(path)
        return out

    # ----------------------------------------------------------------------------- write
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
        """Commit a new generation of ``stage``/``key``; return its manifest.

        Every file goes under a new generation prefix first; the key's ``manifest.json``,
        which names the generation, is published last (one PUT). On any error the new
        generation's objects are deleted and the committed one, if any, stays current.

        Raises
        ------
        StoreWriteError
            If the bucket cannot be written (nothing is committed).
        """
        self.path(stage, key)
        check_output_names(output, figures or {})
        gen = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        prefix = self._gen_prefix(stage, key, gen)
        meta = provenance_metadata(stage, key, version, config, upstream)
        data, files = encode_files(output, figures or {}, meta)
        manifest = build_manifest(
            stage, key, gen, version, config, upstream, output, figures, files, extra
        )
        try:
            for rel, blob in data.items():
                self._put(prefix + rel, blob)
            self._put(self._obj(stage, key, MANIFEST), manifest_bytes(manifest))
        except BaseException as err:
            with contextlib.suppress(Exception):
                self._delete_prefix(prefix)
            if isinstance(err, Exception) and error_code(err)[0]:
                code, status = error_code(err)
                raise StoreWriteError(
                    f"cannot write artifact {stage}/{key[:12]} under {self.root}: {code} "
                    f"(HTTP {status}); nothing was committed (the store is unchanged). Check "
                    "the bucket and the credentials of this machine, then rerun"
                ) from err
            raise
        for rel, blob in data.items():
            self._remember(files[rel]["sha256"], blob)
        if f"{stage}/{key}" in self._held:  # no other write of the key is under way
            with contextlib.suppress(Exception):
                self._clean_key(stage, key)
        return manifest

    # ------------------------------------------------------------------ listing, cleaning
    def stages(self) -> list[str]:
        """The stages with a folder in the store."""
        base = self._obj() + "/" if self.loc.prefix else ""
        return sorted(p["Prefix"][len(base) :].rstrip("/") for p in self._list(base, "/"))

    def keys(self, stage: str) -> list[str]:
        """The keys with a committed manifest (verified or not) for ``stage``."""
        check_name("stage", stage)
        base = self._obj(stage) + "/"
        names = [p["Prefix"][len(base) :].rstrip("/") for p in self._list(base, "/")]
        return sorted(n for n in names if KEY_PATTERN.match(n))

    def history(self, stage: str) -> list[Manifest]:
        """The current manifests of ``stage`` that read back cleanly (for cost estimates)."""
        out = []
        for key in self.keys(stage):
            raw = self._get(self._obj(stage, key, MANIFEST))
            manifest, _ = parse_manifest(raw, key) if raw is not None else (None, "")
            if manifest is not None:
                out.append(manifest)
        return out

    def generations(self, stage: str) -> dict[str, list[str]]:
        """``{key: [generation, ...]}`` of every generation prefix of ``stage`` (any state)."""
        base = self._obj(stage, ".gen") + "/"
        out: dict[str, list[str]] = {}
        for p in self._list(base, "/"):
            key, _, gen = p["Prefix"][len(base) :].rstrip("/").partition(".")
            out.setdefault(key, []).append(gen)
        return out

    def _clean_key(self, stage: str, key: str, gens: list[str] | None = None) -> list[str]:
        """Remove the key's generations no manifest names, once the grace period is over.

        Called with the key's lease held (so no write of the key is under way): an
        uncommitted generation is then one whose writer died, and a replaced one is kept
        for ``grace`` seconds after the manifest that replaced it was published.
        """
        if gens is None:
            gens = self.generations(stage).get(key, [])
        raw = self._get(self._obj(stage, key, MANIFEST))
        current, _ = parse_manifest(raw, key) if raw is not None else (None, "")
        cur_gen = current.get("generation") if current else None
        old = [g for g in gens if g != cur_gen]
        if not old:
            return []
        now = time.time()
        replaced_since: float | None = None
        if raw is not None:
            mkey = self._obj(stage, key, MANIFEST)
            head = self.client.head_object(Bucket=self.loc.bucket, Key=mkey)
            replaced_since = now - head["LastModified"].timestamp()
        removed = []
        for gen in old:
            prefix = self._gen_prefix(stage, key, gen)
            since = replaced_since
            if since is None:
                stamps = [o["LastModified"].timestamp() for o in self._list(prefix)]
                since = now - max(stamps, default=0.0)
            if since >= self.loc.grace_s:
                self._delete_prefix(prefix)
                removed.append(f"{self.root}/{stage}/.gen/{key}.{gen}")
        return removed

    def clean(self, stage: str | None = None) -> list[str]:
        """Remove generations no process needs any more; return what was removed.

        A key is cleaned only if its lease can be taken at once (nobody computes it now):
        uncommitted generations (a write killed midway) and replaced ones older than the
        grace period go.
        """
        removed: list[str] = []
        for name in [stage] if stage else self.stages():
            for key, gens in self.generations(name).items():
                if not KEY_PATTERN.match(key):
                    continue
                lease = Lease(
                    self.client,
                    self.loc.bucket,
                    self._obj(name, f"{key}.lock"),
                    f"{name}/{key[:12]}",
                    self.loc.lease_s,
                )
                if f"{name}/{key}" in self._held:
                    removed += self._clean_key(name, key, gens)
                elif lease.acquire(blocking=False):
                    try:
                        removed += self._clean_key(name, key, gens)
                    finally:
                        lease.release()
        for what in removed:
            log.info("removed %s (no process uses it any more)", what)
        return removed

    def check_writable(self) -> None:
        """Fail now, not after minutes, if the bucket cannot be written and read back.

        Raises
        ------
        StoreWriteError
            Naming the URL and the cause.
        """
        probe = self._obj(
            f".write-probe-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        )
        try:
            self._put(probe, b"probe")
            ok = self._get(probe) == b"probe"
            self.client.delete_object(Bucket=self.loc.bucket, Key=probe)
        except Exception as err:
            code, status = error_code(err)
            reason = f"{code} (HTTP {status})" if code else f"{type(err).__name__}: {err}"
            raise StoreWriteError(
                f"artifact store ILCIRL_STORE_URL={self.url!r} is not writable ({reason}); "
                "check the bucket, the endpoint and this machine's credentials, or point "
                "ILCIRL_STORE_URL elsewhere"
            ) from None
        if not ok:
            raise StoreWriteError(
                f"artifact store ILCIRL_STORE_URL={self.url!r} did not return what was written"
            )
