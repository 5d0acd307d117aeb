"""The ``ilcirl`` command line: help, errors before compute, status, the installed script."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from flows.cli import main, ui_command
from flows.pipeline import PIPELINE, load_stages, stage_keys
from ilcirl_core.config import load_config
from ilcirl_core.stages import StageOutput
from tasks.settings import get_settings
from tasks.store import ArtifactStore
from tests.conftest import QUICK, REPO

ILCIRL = Path(sys.executable).with_name("ilcirl")


@pytest.fixture
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private data folder for one CLI call."""
    monkeypatch.setenv("ILCIRL_DATA_DIR", str(tmp_path / "data"))
    return tmp_path / "data"


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        ([], "status"),
        (["run"], "--refresh"),
        (["status"], "Runs nothing"),
        (["serve"], "prefect server"),
        (["ui"], "127.0.0.1"),
        (["report"], "nothing is recomputed"),
        (["sweep"], "Dask"),
        (["explore"], "exploration.log_stds"),
    ],
)
def test_every_command_has_help(
    argv: list[str], expect: str, capsys: pytest.CaptureFixture
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    assert expect in " ".join(capsys.readouterr().out.split())


def test_bad_override_fails_before_compute(data_dir: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["run", "--config", str(QUICK), "--set", "ilc.batches=-1"]) == 2
    err = capsys.readouterr().err
    assert "ilc.batches" in err and "-1" in err
    assert not (data_dir / "artifacts").exists()


def test_unknown_stage_is_refused(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--only", "nope"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'nope'" in capsys.readouterr().err


def test_unreachable_tracking_fails_before_compute(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")
    assert main(["run", "--config", str(QUICK)]) == 2
    assert "http://127.0.0.1:9" in capsys.readouterr().err
    assert not (data_dir / "artifacts").exists()


def test_serve_without_a_prefect_server_explains_what_to_start(
    capsys: pytest.CaptureFixture,
) -> None:
    assert main(["serve", "--config", str(QUICK)]) == 2
    assert "prefect server start" in capsys.readouterr().err


def test_ui_binds_to_localhost_on_the_embedded_store(data_dir: Path) -> None:
    cmd = ui_command(5123)
    assert cmd[cmd.index("--host") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--port") + 1] == "5123"
    assert cmd[cmd.index("--backend-store-uri") + 1] == f"sqlite:///{data_dir}/mlflow.db"


def test_status_reports_cached_missing_and_corrupt(
    data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    cfg = load_config(QUICK)
    keys = stage_keys(load_stages(), cfg)
    store = ArtifactStore(data_dir / "artifacts")
    out = StageOutput(tables={"trajectory": pd.DataFrame({"t": [0.0, 1.0]})})
    store.write("rto", keys["rto"], out, version=1, config={}, upstream={})
    assert main(["status", "--config", str(QUICK)]) == 0
    lines = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()[2:] if ln.strip()}
    assert "cached" in lines["rto"] and keys["rto"][:12] in lines["rto"]
    assert "missing" in lines["ltv"]
    (store.path("rto", keys["rto"]) / "trajectory.parquet").write_bytes(b"PAR1")
    assert main(["status", "--config", str(QUICK)]) == 0
    assert "corrupt" in capsys.readouterr().out


def test_installed_script_runs_from_another_directory(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "MLFLOW_"))}
    # default data folder: the repository's data/, whatever the working directory (Prefect's
    # home is moved to tmp only so that importing tasks creates nothing in the repository)
    env["ILCIRL_PREFECT_HOME"] = str(tmp_path / "prefect")
    probe = "from tasks.settings import get_settings; print(get_settings().data_dir)"
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.stdout.strip() == str(REPO / "data"), out.stderr
    # the console script, from elsewhere, with a relative config path of the repository
    env.pop("ILCIRL_PREFECT_HOME")
    env["ILCIRL_DATA_DIR"] = str(tmp_path / "data")
    res = subprocess.run(
        [str(ILCIRL), "status", "--config", "configs/quick.yaml"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert str(QUICK) in res.stdout
    for stage in PIPELINE:
        assert f"\n{stage} " in res.stdout
    assert get_settings().data_dir != tmp_path / "data"  # this process is untouched
