"""The fault-injection matrix (``benchmarks/fault_injection.py``), end to end.

About 4-5 minutes (two streams of faults at once): damaged artifacts of every kind, a
damaged tracking store, kill -9 at ten points of a run and inside a write, two concurrent
runs with a refresh, the bad-input list, a full disk and a read-only root (those two need
root to mount a tmpfs).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO


@pytest.mark.slow
def test_every_fault_is_detected_and_recovered(tmp_path: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "benchmarks" / "fault_injection.py"),
            "--workdir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=5400,
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    rows = [ln for ln in res.stdout.splitlines() if ln.startswith("| ") and "---" not in ln]
    body = [r for r in rows[1:] if "**total**" not in r]
    assert len(body) >= 30
    for row in body:
        cells = [c.strip() for c in row.strip("|").split("|")]
        tried, detected, recovered, wrong, stuck = map(int, cells[1:])
        assert (wrong, stuck) == (0, 0), row
        assert detected == recovered == tried, f"{row}\n{res.stderr[-2000:]}"
    total = re.search(r"\*\*total\*\* \| (\d+) \| (\d+) \| (\d+) \| 0 \| 0 \|", res.stdout)
    assert total is not None, res.stdout
