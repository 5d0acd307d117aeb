"""The ``ilcirl`` command line: help, errors before compute, status, the installed script."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import flows.ui
from flows.cli import main
from flows.registry import PIPELINE, load_stages, stage_keys
from flows.ui import ui_command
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
        (["status"], "Computes nothing"),
        (["serve"], "prefect server"),
        (["ui"], "127.0.0.1"),
        (["report"], "nothing is recomputed"),
        (["sweep"], "Dask"),
        (["explore"], "exploration.log_stds"),
        (["diff"], "reproduces a run"),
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


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--only", "rto", "--only", "ltv"],
        ["run", "--until", "rto", "--until", "ltv"],
        ["run", "--refresh", "rto", "--refresh", "ltv"],
        ["explore", "--refresh", "pretrain", "--refresh", "exploration"],
    ],
)
def test_a_stage_option_given_twice_is_refused(
    argv: list[str], capsys: pytest.CaptureFixture
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert f"{argv[1]} given twice ({argv[2]}, {argv[4]}): give it once" in capsys.readouterr().err


def test_ui_on_a_port_in_use_is_one_line_before_anything_starts(
    data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["ui", "--port", str(port)]) == 2
    assert f"--port {port}: 127.0.0.1:{port} is in use" in _one_line(capsys)
    assert not data_dir.exists()  # no MLflow store created


def test_unreachable_tracking_fails_before_compute(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")
    assert main(["run", "--config", str(QUICK)]) == 2
    assert "http://127.0.0.1:9" in capsys.readouterr().err
    assert not list((data_dir / "artifacts").glob("*"))  # no stage started


def test_serve_without_a_prefect_server_explains_what_to_start(
    capsys: pytest.CaptureFixture,
) -> None:
    assert main(["serve", "--config", str(QUICK)]) == 2
    assert "prefect server start" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--timezone", "Mars/Olympus"], "--timezone 'Mars/Olympus' is not an IANA timezone"),
        (["--timezone", "America"], "--timezone 'America' is not an IANA timezone"),  # a folder
        (["--cron", "61 * * * *"], "--cron '61 * * * *' is not a valid cron expression"),
    ],
)
def test_serve_names_a_bad_schedule_before_anything_else(
    flags: list[str], needle: str, capsys: pytest.CaptureFixture
) -> None:
    """Before the server check: a bad schedule is the error even where no server runs."""
    assert main(["serve", "--config", str(QUICK), *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err and "prefect server start" not in err and "Traceback" not in err


def test_ui_binds_to_localhost_on_the_embedded_store(data_dir: Path) -> None:
    cmd = ui_command(5123)
    assert cmd[cmd.index("--host") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--port") + 1] == "5123"
    assert cmd[cmd.index("--backend-store-uri") + 1] == f"sqlite:///{data_dir}/mlflow.db"
    assert cmd[cmd.index("--workers") + 1] == "1"  # one person browsing: one worker
    assert ui_command(5123, workers=3)[cmd.index("--workers") + 1] == "3"


def test_ui_server_env_hides_starlettes_deprecation_and_keeps_the_users_filters() -> None:
    warn = (
        "import warnings; warnings.warn('starlette.middleware.wsgi is deprecated and will be "
        "removed', UserWarning); warnings.warn('another one', UserWarning)"
    )

    def stderr(env: dict[str, str]) -> str:
        run = subprocess.run([sys.executable, "-c", warn], env=env, capture_output=True, text=True)
        return run.stderr

    base = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    assert "starlette.middleware.wsgi" in stderr(base)
    quiet = stderr(flows.ui.ui_env(base))
    assert "starlette.middleware.wsgi" not in quiet and "another one" in quiet
    mine = flows.ui.ui_env({**base, "PYTHONWARNINGS": "ignore:another one"})
    assert mine["PYTHONWARNINGS"].startswith("ignore:another one,")
    assert mine["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"
    assert stderr(mine) == ""


def test_ui_starts_its_server_with_the_workers_asked_for_and_no_job_runner(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    started: list[tuple[list[str], dict[str, str]]] = []

    class Exited:  # a server that has already ended: serve_ui returns at once
        def __init__(self, args: list[str], env: dict[str, str]) -> None:
            started.append((list(args), env))

        def running(self) -> bool:
            return False

        def stop(self) -> int:
            return 0

    monkeypatch.setattr(flows.ui, "Supervised", Exited)
    monkeypatch.setattr(flows.ui.signal, "signal", lambda *args: None)
    assert flows.ui.serve_ui(5123, workers=2) == 0
    ((args, env),) = started
    assert args[args.index("--workers") + 1] == "2"
    assert env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"
    assert env["ILCIRL_DATA_DIR"] == str(data_dir)  # the rest of the environment is kept


@pytest.mark.parametrize("flags", [["--workers", "0"], ["--port", "0"]])
def test_ui_refuses_a_bad_port_or_worker_count(
    flags: list[str], data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["ui", *flags]) == 2
    err = capsys.readouterr().err
    assert f"{flags[0]} 0: must be" in err and "Traceback" not in err
    assert not (data_dir / "mlflow.db").exists()  # refused before the store is touched


def test_diff_exit_code_says_whether_the_shared_keys_agree(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    here, other = ArtifactStore(data_dir / "artifacts"), ArtifactStore(tmp_path / "o" / "artifacts")

    def write(store: ArtifactStore, key: str, t_end: float, wall: float) -> None:
        table = pd.DataFrame({"t": [0.0, t_end], "wall_s": [0.0, wall]})
        out = StageOutput(tables={"trajectory": table})
        store.write("rto", key, out, version=1, config={}, upstream={})

    write(here, "a" * 64, 1.0, 0.5)
    write(other, "b" * 64, 1.0, 0.5)
    assert main(["diff", str(tmp_path / "o")]) == 1  # nothing shared: nothing confirmed
    assert "no key in both stores" in capsys.readouterr().out
    write(other, "a" * 64, 1.0, 0.7)
    assert main(["diff", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert f"rto         {'a' * 12}   timing only" in out and "only in the other: rto bbbb" in out
    write(other, "a" * 64, 2.0, 0.7)
    assert main(["diff", str(tmp_path / "o" / "artifacts"), "--stage", "rto"]) == 1
    assert "trajectory.parquet: t (1 rows, max |Δ| 1)" in capsys.readouterr().out
    assert main(["diff", str(tmp_path / "nowhere")]) == 2
    assert "no such folder" in capsys.readouterr().err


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
    assert "stored" in lines["rto"] and keys["rto"][:12] in lines["rto"]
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


# ------------------------------------------------------- one clear line, before anything
def _one_line(capsys: pytest.CaptureFixture) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("override", "needles"),
    [
        ("disturbance.v=.inf", ["'disturbance.v'", "inf", "finite"]),
        ("plant.lambda1=.nan", ["'plant.lambda1'", "nan", "finite"]),
        # text that a float field would read as inf or nan (YAML keeps it as text)
        ("plant.V=inf", ["'plant.V' = 'inf'", "finite"]),
        ("plant.V=nan", ["'plant.V' = 'nan'", "finite"]),
        ("disturbance.offset=-Infinity", ["'disturbance.offset' = '-Infinity'", "finite"]),
        ("online.alpha=1e400", ["'online.alpha' = '1e400'", "finite"]),
        ("online.episodes=1e12", ["'online.episodes' = '1e12'", "YAML reads this as text"]),
        ("ilc.batches=true", ["'ilc.batches'", "True", "int is expected"]),
        ("online.episodes=1.0e+12", ["'online.episodes'", "1000000000000", "less than or equal"]),
        ("online.episodes=[1,", ["online.episodes=[1,", "not valid YAML"]),
        ("online.seeds=[-1]", ["'online.seeds.0'", "-1", "greater than or equal to 0"]),
        # a fixed-length tuple short of items: the field and its length, in one problem
        (
            "plant.x0=[1.0]",
            ["invalid configuration: config field 'plant.x0' = [1.0]: 1 value given", "4 needed"],
        ),
        ("plant.x0=[1, 0, 323, 323, 1]", ["'plant.x0'", "at most 4 items"]),
    ],
)
def test_bad_values_give_one_line_and_rc_2_before_anything_starts(
    data_dir: Path, capsys: pytest.CaptureFixture, override: str, needles: list[str]
) -> None:
    t0 = time.monotonic()
    assert main(["run", "--config", str(QUICK), "--set", override]) == 2
    err = _one_line(capsys)
    for needle in needles:
        assert needle in err
    assert not data_dir.exists()  # no store, no tracking, no Prefect home touched
    assert time.monotonic() - t0 < 10


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["ui", "--port", "-5"], "--port -5: must be a TCP port, 1-65535"),
        (["ui", "--port", "70000"], "--port 70000: must be a TCP port, 1-65535"),
        (["sweep", "--seeds", "0", "0"], "seed(s) [0] given more than once"),
        (["sweep", "--seeds", "-1"], "seeds [-1]: a seed is an integer >= 0"),
        (["sweep", "--scenarios", "nope"], "ilcirl sweep: unknown scenario(s) ['nope']"),
        (["report", "0123abcd", "--set", "ilc.batches=3"], "--set applies to a config file"),
        (["report"], "ilcirl report: give a pipeline run id (or prefix), or a config (RUN or"),
        (["report", "0123abcd", "--config", str(QUICK)], "as RUN or as --config, not both"),
        (["report", "--config", "nosuch.yaml"], "nosuch.yaml' does not exist (the configs shipped"),
    ],
)
def test_bad_command_arguments_give_one_line_before_anything_starts(
    data_dir: Path, capsys: pytest.CaptureFixture, argv: list[str], needle: str
) -> None:
    assert main(argv) == 2
    assert needle in _one_line(capsys)
    assert not data_dir.exists()


def test_only_without_its_upstream_in_the_store_stops_before_prefect_starts(
    data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["run", "--config", str(QUICK), "--only", "ltv"]) == 2
    err = _one_line(capsys)
    assert "stage ltv needs the artifacts of ['rto'], which are not in the store" in err
    assert not (data_dir / "prefect" / "prefect.db").exists()  # no Prefect server started
    assert not (data_dir / "mlflow.db").exists()


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"", "is empty"),
        (b"# only a comment\n", "is empty"),
        (b"name: q\xff\n", "is not UTF-8 text"),
        (None, "is a directory"),
        (b"name: q\nseed: [1,\n", "is not valid YAML: expected the node content"),
        (
            b"name: q\n  seed: 1\n",
            "is not valid YAML: mapping values are not allowed here at line 2",
        ),
    ],
)
def test_bad_config_files_give_one_line(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture, content, needle: str
) -> None:
    path = tmp_path / "cfg"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    assert main(["run", "--config", str(path)]) == 2
    err = _one_line(capsys)
    assert str(path) in err and needle in err
    assert not data_dir.exists()


def test_inf_as_text_in_a_config_file_is_refused_as_not_finite(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("name: q\nplant:\n  V: inf\n")  # YAML reads `inf` (not `.inf`) as text
    assert main(["run", "--config", str(path)]) == 2
    assert "config field 'plant.V' = 'inf': must be a finite number" in _one_line(capsys)
    assert not data_dir.exists()


def test_a_prefect_url_that_answers_nothing_is_one_line(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")
    t0 = time.monotonic()
    assert main(["run", "--config", str(QUICK)]) == 2
    err = _one_line(capsys)
    assert "PREFECT_API_URL='http://127.0.0.1:9/api' cannot be reached" in err
    assert time.monotonic() - t0 < 30
    assert not list((data_dir / "artifacts").glob("*"))


def test_an_unwritable_artifact_root_is_found_at_once(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("ILCIRL_ARTIFACT_ROOT", str(blocker / "artifacts"))
    t0 = time.monotonic()
    assert main(["run", "--config", str(QUICK)]) == 2
    err = _one_line(capsys)
    assert f"artifact store {blocker}/artifacts is not writable" in err
    assert time.monotonic() - t0 < 10


def _damage_sqlite(db: Path) -> None:
    """Overwrite the header of a b-tree page (what a few flipped bytes on disk do)."""
    data = bytearray(db.read_bytes())
    page = 4096
    assert len(data) >= 4 * page
    data[2 * page : 2 * page + 8] = b"\xff" * 8
    db.write_bytes(bytes(data))


def test_a_damaged_tracking_store_stops_the_run_and_spares_the_artifacts(
    data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    from tasks.tracking import Tracker

    Tracker().check()  # creates the store (schema, experiment)
    store = ArtifactStore(data_dir / "artifacts")
    cfg = load_config(QUICK)
    key = stage_keys(load_stages(), cfg)["rto"]
    out = StageOutput(tables={"trajectory": pd.DataFrame({"t": [0.0, 1.0]})})
    manifest = store.write("rto", key, out, version=1, config={}, upstream={})
    before = {p: p.read_bytes() for p in store.file_paths(manifest)}
    db = data_dir / "mlflow.db"
    _damage_sqlite(db)
    capsys.readouterr()
    assert main(["run", "--config", str(QUICK)]) == 2
    err = _one_line(capsys)
    assert f"the MLflow store {db} is damaged" in err and "mv " in err
    assert {p: p.read_bytes() for p in store.file_paths(manifest)} == before
    assert store.lookup("rto", key).manifest == manifest


def test_a_store_killed_inside_a_transaction_is_rolled_back_not_called_damaged(
    tmp_path: Path,
) -> None:
    """kill -9 inside a write leaves a hot journal; the check rolls it back (what SQLite
    does for the next writer) instead of failing on it as a read-only connection does."""
    import sqlite3

    from tasks.tracking import check_sqlite

    db = tmp_path / "mlflow.db"
    writer = (
        "import os, sqlite3, sys\n"
        "c = sqlite3.connect(sys.argv[1], isolation_level=None)\n"
        "c.execute('create table t(x)')\n"
        "c.execute('insert into t values (1)')\n"
        "c.execute('begin')\n"
        "for i in range(300): c.execute('insert into t values (randomblob(10000))')\n"
        "c.execute('update t set x = 2')\n"
        "os.kill(os.getpid(), 9)\n"
    )
    proc = subprocess.run([sys.executable, "-c", writer, str(db)])
    assert proc.returncode == -9
    assert db.with_name("mlflow.db-journal").stat().st_size > 0  # the hot journal
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as ro:  # what the check did before
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            ro.execute("PRAGMA quick_check").fetchall()
    check_sqlite(db)
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT x FROM t").fetchall() == [(1,)]


def test_status_estimates_the_stages_to_compute(
    data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["status", "--config", str(QUICK), "--set", "online.episodes=50000"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in out.splitlines()[2:] if ln.strip()}
    assert "missing" in lines["online"] and "to compute" in lines["online"]
    assert " h to compute" in lines["online"]  # 50000 episodes: hours, said before starting
    # and what the whole run would take, in the words of the run's own plan
    from flows.preflight import print_plan
    from flows.registry import plan, upstream_map

    totals = out.split("a run of this config now:\n")[1].splitlines()
    assert totals[0].startswith(f"  {len(PIPELINE)} stage(s) to compute: ≈ ")
    assert " h of computation one after the other (longest: online" in totals[0]
    stages = load_stages(PIPELINE)
    cfg = load_config(QUICK, ["online.episodes=50000"])
    print_plan(stages, cfg, plan(list(PIPELINE), upstream=upstream_map(stages)))
    assert capsys.readouterr().out.splitlines()[-len(totals) :] == totals


def test_status_of_a_stored_run_adds_nothing_up(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from flows.preflight import estimate_lines
    from flows.registry import PlanRow

    stages = load_stages(PIPELINE)
    stored = [PlanRow(s, "k" * 16, "run", "store", 0.0, "") for s in PIPELINE]
    assert estimate_lines(stages, stored) == []
    monkeypatch.setenv("ILCIRL_WORKERS", "2")
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:1/api")  # no server to start
    one = [*stored[:-1], PlanRow("compare", "k" * 16, "run", "compute", 3.0, "")]
    assert estimate_lines(stages, one) == [
        "  1 stage(s) to compute: ≈ 3 s of computation one after the other"
        " (longest: compare, ≈ 3 s)"
    ]  # one stage: no side-by-side line


def test_plan_estimates_the_run_side_by_side(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """The plan adds up the stages' estimates and, with two processes, estimates the run
    with the independent stages side by side: shorter than the sum, as long as the
    schedule the stage pool follows."""
    from flows.preflight import print_plan
    from flows.registry import format_duration, plan, upstream_map
    from tasks._pool import estimated_wall

    cfg, stages = load_config(QUICK), load_stages(PIPELINE)
    actions = plan(list(PIPELINE), upstream=upstream_map(stages))
    monkeypatch.setenv("ILCIRL_WORKERS", "2")
    rows = print_plan(stages, cfg, actions)
    out = capsys.readouterr().out
    secs = {r.name: r.seconds for r in rows}
    wall = estimated_wall(list(PIPELINE), upstream_map(stages), secs, 2)
    assert wall < sum(secs.values())
    assert f"{format_duration(wall)} side by side in 2 processes" in out
    monkeypatch.setenv("ILCIRL_WORKERS", "1")
    print_plan(stages, cfg, actions)
    assert "side by side" not in capsys.readouterr().out


def test_the_plan_adds_the_last_start_of_prefects_server(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, tmp_path: Path
) -> None:
    """A computing run's plan names the temporary server it starts: as long as the last
    start on this machine took (kept in the cache folder), or that it is not timed yet;
    whatever the processes; with a configured Prefect API nothing starts."""
    from flows.preflight import print_plan
    from flows.registry import plan, upstream_map
    from tasks.prefect_server import last_start_seconds, record_start_seconds

    monkeypatch.setenv("ILCIRL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    cfg, stages = load_config(QUICK), load_stages(PIPELINE)
    actions = plan(list(PIPELINE), upstream=upstream_map(stages))

    def start_lines() -> list[str]:
        print_plan(stages, cfg, actions)
        return [ln for ln in capsys.readouterr().out.splitlines() if "Prefect's temporary" in ln]

    assert last_start_seconds() is None
    assert start_lines() == [
        "  and the start of Prefect's temporary server (not timed on this machine yet)"
    ]
    record_start_seconds(17.4)
    assert last_start_seconds() == 17.4
    for workers in ("1", "2"):
        monkeypatch.setenv("ILCIRL_WORKERS", workers)
        expected = (
            "  and ≈ 17 s to start Prefect's temporary server (its last start on this machine)"
        )
        assert start_lines() == [expected]
    for garbled in ("garbled", "inf", "-3"):
        (tmp_path / "cache" / "prefect-start-seconds.txt").write_text(garbled)
        assert last_start_seconds() is None
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:1/api")
    assert start_lines() == []


def test_run_summary_prints_the_parent_run_page_when_a_ui_is_known(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from flows.cli import _print_where

    result = {"parent_run_id": "abc123", "experiment_id": "7"}
    _print_where(result, time.perf_counter())
    assert "ilcirl ui" in capsys.readouterr().out  # embedded store, no UI known: say how
    monkeypatch.setenv("ILCIRL_MLFLOW_UI", "http://127.0.0.1:5123/")
    _print_where(result, time.perf_counter())
    out = capsys.readouterr().out
    assert "http://127.0.0.1:5123/#/experiments/7/runs/abc123?workflowType=machine_learning" in out


def test_explore_prints_its_errors_per_log_std(
    data_dir: Path, capsys: pytest.CaptureFixture
) -> None:
    """The summary ``explore`` prints is the stored study table's, row by row."""
    from flows.cli import _print_exploration

    study = pd.DataFrame(
        {
            "log_std_init": [-3.0, -1.0],
            "train_mse_tracked_last_100": [0.25, 1.5],
            "eval_agent_alone_mse_tracked_end": [0.125, 2.0],
            "n_seeds": [2, 2],
        }
    )
    store = ArtifactStore(data_dir / "artifacts")
    out = StageOutput(tables={"study": study})
    store.write("exploration", "e" * 64, out, version=3, config={}, upstream={})
    _print_exploration({"stages": {"exploration": {"key": "e" * 64}}})
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2].split() == ["-3.00", "0.2500", "0.1250", "2"]
    assert lines[-1].split() == ["-1.00", "1.5000", "2.0000", "2"]
    _print_exploration({"stages": {"exploration": {"key": "f" * 64}}})  # not stored: silent
    assert capsys.readouterr().out == ""


def test_version_names_the_package_and_the_commit(capsys: pytest.CaptureFixture) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"ilcirl {version('ilcirl')}, commit ")
    commit = out.split("commit ")[1].strip().removesuffix("+dirty")
    assert commit == "unknown" or (len(commit) == 40 and int(commit, 16) >= 0)
