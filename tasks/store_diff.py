"""Compare what two artifact stores hold under the same keys.

Two runs of one config and code give the same keys; their artifacts should then be the same
but for wall-clock measurements (columns and metrics named ``*wall_s*`` or ``*time_s*``,
and the rows of such metrics in a long series table). :func:`compare_artifacts` says, for
one key, whether that holds and, where it does not, what differs; :func:`diff_stores` does
it for every key the two stores share (``ilcirl diff``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import pandas as pd

from tasks.artifact import Manifest

#: substrings of the names of wall-clock measurements (columns, metrics, series rows)
TIMING = ("wall_s", "time_s")

Verdict = Literal["identical", "timing only", "different"]


class Store(Protocol):
    """What the comparison reads of a store (a folder's or an object store's)."""

    def keys(self, stage: str) -> list[str]: ...

    def lookup(self, stage: str, key: str) -> Any: ...

    def read_table(self, manifest: Manifest, rel: str) -> pd.DataFrame: ...


def is_timing(name: str) -> bool:
    """Whether ``name`` is a wall-clock measurement (see :data:`TIMING`)."""
    return any(t in name for t in TIMING)


@dataclass
class KeyDiff:
    """The comparison of one key's artifacts in two stores.

    Attributes
    ----------
    stage, key
        The artifact.
    verdict
        ``identical`` (every file byte for byte), ``timing only`` (only wall-clock
        measurements differ) or ``different``.
    differences
        What differs, one line per file, metric or summary field (empty unless ``different``).
    """

    stage: str
    key: str
    verdict: Verdict
    differences: list[str] = field(default_factory=list)


def _without_timing(table: pd.DataFrame) -> pd.DataFrame:
    if "metric" in table.columns:  # a long series: its timing rows go
        table = table[~table["metric"].astype(str).map(is_timing)].reset_index(drop=True)
    return table[[c for c in table.columns if not is_timing(str(c))]]


def _table_difference(name: str, a: pd.DataFrame, b: pd.DataFrame) -> str | None:
    """What differs between two tables once their timing is dropped (None: nothing)."""
    a, b = _without_timing(a), _without_timing(b)
    if list(a.columns) != list(b.columns):
        return f"{name}: columns {sorted(set(a.columns) ^ set(b.columns))} in one only"
    if len(a) != len(b):
        return f"{name}: {len(a)} rows against {len(b)}"
    try:
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    except AssertionError:
        pass
    else:
        return None
    parts = []
    for col in a.columns:
        x, y = a[col].to_numpy(), b[col].to_numpy()
        if pd.api.types.is_numeric_dtype(a[col]) and pd.api.types.is_numeric_dtype(b[col]):
            xf, yf = x.astype(float), y.astype(float)
            same = (xf == yf) | (np.isnan(xf) & np.isnan(yf))
            if not same.all():
                gap = np.nanmax(np.abs(xf - yf)) if np.isfinite(xf - yf).any() else np.nan
                parts.append(f"{col} ({int((~same).sum())} rows, max |Δ| {gap:.3g})")
        elif not a[col].equals(b[col]):
            parts.append(f"{col} ({int((a[col] != b[col]).sum())} rows)")
    return f"{name}: " + (", ".join(parts) or "dtypes differ")


def compare_artifacts(a: Store, ma: Manifest, b: Store, mb: Manifest) -> KeyDiff:
    """Compare one key's verified manifests ``ma`` (in ``a``) and ``mb`` (in ``b``).

    Files with equal checksums are equal. A table whose checksum differs is read and compared
    without its timing; a blob or figure whose checksum differs is a difference. Metrics and
    the summary are compared without their timing, exactly.
    """
    found: list[str] = []
    for field_name, label in (("metrics", "metric"), ("summary", "summary")):
        fa, fb = ma.get(field_name, {}), mb.get(field_name, {})
        for k in sorted(set(fa) | set(fb)):
            if not is_timing(k) and not _same_value(fa.get(k), fb.get(k)):
                found.append(f"{label} {k}: {fa.get(k)} against {fb.get(k)}")
    files_a, files_b = ma["files"], mb["files"]
    found += [f"{rel}: in one store only" for rel in sorted(set(files_a) ^ set(files_b))]
    changed = [
        r
        for r in sorted(set(files_a) & set(files_b))
        if files_a[r]["sha256"] != files_b[r]["sha256"]
    ]
    for rel in changed:
        if not rel.endswith(".parquet"):
            found.append(f"{rel}: other bytes")
            continue
        problem = _table_difference(rel, a.read_table(ma, rel), b.read_table(mb, rel))
        if problem is not None:
            found.append(problem)
    if found:
        return KeyDiff(ma["stage"], ma["key"], "different", found)
    if changed or any(ma.get(f) != mb.get(f) for f in ("metrics", "summary")):
        return KeyDiff(ma["stage"], ma["key"], "timing only")
    return KeyDiff(ma["stage"], ma["key"], "identical")


def _same_value(x: Any, y: Any) -> bool:
    """Equal, or both NaN."""
    return bool(x == y) or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)


@dataclass
class StoreDiff:
    """Every key two stores share, compared; the keys only one of them holds."""

    compared: list[KeyDiff]
    only_a: list[tuple[str, str]]
    only_b: list[tuple[str, str]]
    unreadable: list[str]

    @property
    def same(self) -> bool:
        """Whether every shared key holds the same artifacts but for wall-clock times."""
        return not self.unreadable and all(d.verdict != "different" for d in self.compared)


def diff_stores(a: Store, b: Store, stages: Iterable[str]) -> StoreDiff:
    """Compare the artifacts of ``stages`` that ``a`` and ``b`` hold under the same keys.

    A key that is damaged in either store (its manifest or a file not as committed) is
    listed as unreadable, not compared.
    """
    out = StoreDiff([], [], [], [])
    for stage in stages:
        keys_a, keys_b = set(a.keys(stage)), set(b.keys(stage))
        out.only_a += [(stage, k) for k in sorted(keys_a - keys_b)]
        out.only_b += [(stage, k) for k in sorted(keys_b - keys_a)]
        for key in sorted(keys_a & keys_b):
            la, lb = a.lookup(stage, key), b.lookup(stage, key)
            bad = [
                f"{w}: {x.reason or x.status}"
                for w, x in (("a", la), ("b", lb))
                if x.status != "hit"
            ]
            if bad:
                out.unreadable.append(f"{stage} {key[:12]}: " + "; ".join(bad))
                continue
            out.compared.append(compare_artifacts(a, la.manifest, b, lb.manifest))
    return out
