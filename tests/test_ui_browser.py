"""``ilcirl ui`` seen in a browser: what one real pipeline run shows.

Runs ``benchmarks/ui_check_run.py``, which runs the quick pipeline, starts ``ilcirl ui``
on its data folder and drives headless Chromium (Debian: ``apt-get install -y chromium
chromium-driver``): the printed address's runs table, a stage run's datasets, the compare
run's comparison table and the registered model's pages, each checked against MLflow's
REST API of the same server.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

#: the screenshots of ``benchmarks/ui_check_run.py``
RUN_SHOTS = (
    "ilcirl-ui.png",
    "run-online-datasets.png",
    "run-compare-comparison-table.png",
    "model-page.png",
    "model-version-page.png",
)


@pytest.mark.slow
def test_a_real_run_shows_its_runs_table_datasets_tables_and_model(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "ui_check_run.py"), "--out", str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "FAIL" not in res.stdout
    assert res.stdout.count("  ok   ") >= 24, res.stdout
    for name in RUN_SHOTS:
        assert (tmp_path / name).stat().st_size > 10_000, name
