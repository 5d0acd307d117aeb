"""Each stage task through ``.fn`` against a temporary store (no Prefect server needed)."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
from prefect import task

import tasks.ltv as ltv
import tasks.rto as rto
from ilcirl_core.config import ExperimentConfig, load_config
from ilcirl_core.stages import StageOutput
from tasks._prefect import stage_state, task_options
from tasks._stage import StageSpec, Upstream, load_tables, stage_key
from tasks.store import ArtifactStore, parquet_provenance
from tasks.tracking import Tracker, TrackingError
from tests.conftest import QUICK


@pytest.fixture(scope="module")
def cfg() -> ExperimentConfig:
    return load_config(QUICK)


@pytest.fixture(scope="module")
def seeded_store(tmp_path_factory: pytest.TempPathFactory, cfg: ExperimentConfig) -> Path:
    """A store holding the quick config's rto artifact, computed once for this module."""
    root = tmp_path_factory.mktemp("seeded") / "artifacts"
    mp = pytest.MonkeyPatch()
    mp.setenv("ILCIRL_ARTIFACT_ROOT", str(root))
    try:
        assert rto.run.fn(cfg).name == "Computed"
    finally:
        mp.undo()
    return root


@pytest.fixture
def store(
    tmp_path: Path, seeded_store: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[ArtifactStore]:
    """A private copy of the seeded store, made the default store of the tasks."""
    root = tmp_path / "artifacts"
    shutil.copytree(seeded_store, root, symlinks=True)
    monkeypatch.setenv("ILCIRL_ARTIFACT_ROOT", str(root))
    yield ArtifactStore(root)


def _rto_manifest(cfg: ExperimentConfig) -> dict:
    state = rto.run.fn(cfg)
    assert state.name == "FromStore"
    return state.result()


def test_rto_computes_then_hits_with_identical_manifest(
    cfg: ExperimentConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ILCIRL_ARTIFACT_ROOT", str(tmp_path / "fresh"))
    first = rto.run.fn(cfg)
    second = rto.run.fn(cfg)
    assert (first.name, second.name) == ("Computed", "FromStore")
    m1, m2 = first.result(), second.result()
    assert m1 == m2
    assert m1["stage"] == "rto" and m1["upstream"] == {}
    assert m1["config"] == cfg.section("plant", "time", "rto")
    tables = load_tables(m1)
    assert set(tables) == {"trajectory", "summary"}
    assert len(tables["trajectory"]) == cfg.time.steps + 1
    assert tables["summary"]["status"].iloc[0] == m1["summary"]["status"]
    assert "figures/trajectory.png" in m1["files"]


def test_ltv_computes_then_hits_with_identical_manifest(
    cfg: ExperimentConfig, store: ArtifactStore
) -> None:
    up = {"rto": _rto_manifest(cfg)}
    first, second = ltv.run.fn(cfg, up), ltv.run.fn(cfg, up)
    assert (first.name, second.name) == ("Computed", "FromStore")
    m = first.result()
    assert m == second.result()
    assert m["upstream"] == {"rto": up["rto"]["key"]}
    tables = load_tables(m)
    assert set(tables) == {"matrices", "lifted", "validation"}
    assert m["files"]["validation.parquet"]["rows"] == 4  # C_A, C_B, T, T_J
    prov = parquet_provenance(store.path("ltv", m["key"]) / "lifted.parquet")
    assert prov["config"] == cfg.section(*ltv.SPEC.reads)
    assert prov["upstream"] == {"rto": up["rto"]["key"]}


@pytest.mark.parametrize(
    ("spec", "read", "unread"),
    [
        (rto.SPEC, "rto.tol=1e-7", "ltv.sigma_u=0.2"),
        (rto.SPEC, "plant.V=1100", "seed=3"),
        (rto.SPEC, "time.rk4_substeps=10", "disturbance.plant_overrides.kinetics_scale=1.1"),
        (ltv.SPEC, "ltv.sigma_u=0.2", "ilc.batches=20"),
        (ltv.SPEC, "ltv.validation_seed=3", "seed=3"),
    ],
)
def test_key_follows_read_fields_only(
    cfg: ExperimentConfig, spec: StageSpec, read: str, unread: str
) -> None:
    up = {u: "0" * 64 for u in spec.upstream}
    base = stage_key(spec, cfg, up)
    assert stage_key(spec, load_config(QUICK, [read]), up) != base
    assert stage_key(spec, load_config(QUICK, [unread]), up) == base


def test_upstream_key_enters_downstream_key(cfg: ExperimentConfig) -> None:
    assert stage_key(ltv.SPEC, cfg, {"rto": "0" * 64}) != stage_key(
        ltv.SPEC, cfg, {"rto": "1" * 64}
    )
    with pytest.raises(ValueError, match=r"needs upstream keys for \['rto'\]"):
        stage_key(ltv.SPEC, cfg, {})


def test_unread_field_change_is_a_cache_hit_read_field_change_computes(
    cfg: ExperimentConfig, store: ArtifactStore
) -> None:
    up = {"rto": _rto_manifest(cfg)}
    base = ltv.run.fn(cfg, up).result()
    unread = ltv.run.fn(load_config(QUICK, ["ilc.batches=20"]), up)
    assert unread.name == "FromStore" and unread.result() == base
    changed = ltv.run.fn(load_config(QUICK, ["ltv.validation_batches=2"]), up)
    assert changed.name == "Computed"
    assert changed.result()["key"] != base["key"]
    assert sorted(store.keys("ltv")) == sorted([base["key"], changed.result()["key"]])


def test_truncated_parquet_is_detected_and_recomputed(
    cfg: ExperimentConfig, store: ArtifactStore, caplog: pytest.LogCaptureFixture
) -> None:
    up = {"rto": _rto_manifest(cfg)}
    m = ltv.run.fn(cfg, up).result()
    good_table = load_tables(m)["lifted"]
    target = store.path("ltv", m["key"]) / "lifted.parquet"
    good = target.read_bytes()
    target.write_bytes(good[: len(good) // 3])
    assert store.lookup("ltv", m["key"]).status == "corrupt"
    with caplog.at_level("WARNING", logger="ilcirl"):
        again = ltv.run.fn(cfg, up)
    assert again.name == "Recomputed"
    assert "corrupt" in caplog.text and "lifted.parquet" in caplog.text
    assert store.lookup("ltv", m["key"]).status == "hit"
    assert target.read_bytes() == good  # deterministic stage: same bytes again
    pd.testing.assert_frame_equal(load_tables(again.result())["lifted"], good_table)


def test_refresh_recomputes_a_valid_artifact(cfg: ExperimentConfig, store: ArtifactStore) -> None:
    up = {"rto": _rto_manifest(cfg)}
    ltv.run.fn(cfg, up)
    assert ltv.run.fn(cfg, up, refresh=True).name == "Recomputed"


def test_an_edited_manifest_is_recomputed_and_tracked_right(
    cfg: ExperimentConfig, store: ArtifactStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One digit of a metric changed in a still valid manifest: the stage is not taken from
    the store, it is recomputed, and MLflow gets the recomputed value, not the edited one."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("ILCIRL_MLFLOW_ARTIFACTS", str(tmp_path / "mlruns"))
    manifest = _rto_manifest(cfg)
    true_value = manifest["metrics"]["objective"]
    path = store.folder(manifest) / "manifest.json"
    text = path.read_text()
    edited = text.replace(f'"objective": {true_value!r}', f'"objective": {true_value + 1.0!r}')
    assert edited != text
    path.write_text(edited)
    tracker = Tracker()
    parent = tracker.start_pipeline(
        config={}, config_hash="x", flow_run_id=None, run_name="edited-manifest"
    )
    state = rto.run.fn(cfg, parent_run_id=parent)
    assert state.name == "Recomputed"
    assert state.result()["metrics"]["objective"] == pytest.approx(true_value, rel=1e-9)
    child = tracker.client.search_runs(
        [tracker.experiment_id()], f"tags.`mlflow.parentRunId` = '{parent}'"
    )[0]
    assert child.data.metrics["objective"] == pytest.approx(true_value, rel=1e-9)
    assert child.data.tags["cache_source"] == "recomputed"


def test_upstream_is_read_only(cfg: ExperimentConfig) -> None:
    up = Upstream(tables={"rto": {}}, blobs={"pretrain": {"agent.zip": b"x"}})
    with pytest.raises(TypeError):
        up.tables["rto"] = {}
    with pytest.raises(TypeError):
        up.blobs["pretrain"]["agent.zip"] = b"y"


def _boom(cfg: ExperimentConfig, upstream: object, progress: object) -> StageOutput:
    raise RuntimeError("solver exploded")


BOOM = StageSpec(name="boom", version=1, reads=("rto",), compute=_boom)


@task(**task_options(BOOM))
def boom_task(cfg: ExperimentConfig, upstream: dict | None = None):
    return stage_state(BOOM, cfg, upstream)


def test_failing_stage_leaves_no_artifact_folder(
    cfg: ExperimentConfig, store: ArtifactStore
) -> None:
    with pytest.raises(RuntimeError, match="solver exploded"):
        boom_task.fn(cfg)
    key = stage_key(BOOM, cfg, {})
    assert not store.path("boom", key).exists()
    leftovers = [p.name for p in (store.root / "boom").iterdir() if not p.name.endswith(".lock")]
    assert leftovers == []


def test_unreachable_tracking_server_fails_fast_with_the_uri(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")  # discard port: refused
    with pytest.raises(TrackingError, match=r"http://127\.0\.0\.1:9.*cannot be reached"):
        Tracker().check(timeout_s=2)


def test_estimate_uses_the_cost_measured_on_earlier_artifacts(tmp_path: Path) -> None:
    from tasks._stage import estimate_seconds

    spec = StageSpec(
        name="costly",
        version=1,
        reads=("online",),
        compute=_boom,
        work=lambda c: float(c.online.episodes),
        seconds_per_unit=0.5,
    )
    store = ArtifactStore(tmp_path)
    cfg = load_config(QUICK, ["online.episodes=100"])
    seconds, basis = estimate_seconds(spec, cfg, store)
    assert (seconds, basis) == (50.0, "default cost per unit")
    out = StageOutput(tables={"t": pd.DataFrame({"x": [1.0]})})
    # three runs of a similar size (within 4x of 100 units) and one far smaller, whose
    # fixed costs make its cost per unit no guide to this one
    runs = [(100.0, 100.0), (90.0, 30.0), (800.0, 400.0), (50.0, 10.0)]
    for i, (secs, units) in enumerate(runs):
        extra = {"compute_seconds": secs, "work_units": units}
        store.write("costly", f"{i}" * 64, out, version=1, config={}, upstream={}, extra=extra)
    seconds, basis = estimate_seconds(spec, cfg, store)
    assert seconds == pytest.approx(100 * 2.0)  # median of 1, 3 and 2 s per unit
    assert basis == "measured on 3 earlier artifact(s) like it"
    # a run 10x larger than any of them has none like it: the default again
    big = load_config(QUICK, ["online.episodes=5000"])
    assert estimate_seconds(spec, big, store) == (2500.0, "default cost per unit")


def test_a_broken_costs_file_loses_estimates_not_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """An unreadable ``stage_costs.json``, or an entry that is no cost, gives no default
    (said in a warning and in the estimate's basis) instead of failing the plan."""
    import tasks._stage as stage_mod

    spec = StageSpec(
        name="costly", version=1, reads=("online",), compute=_boom, work=lambda c: 100.0
    )
    cfg, store = load_config(QUICK), ArtifactStore(tmp_path / "store")
    bad = tmp_path / "costs.json"
    monkeypatch.setattr(stage_mod, "COSTS_FILE", bad)
    for text in ("{not json", '{"other": {}}', '{"seconds_per_unit": [1, 2]}', None):
        stage_mod.default_costs.cache_clear()
        if text is None:
            bad.unlink()
        else:
            bad.write_text(text)
        with caplog.at_level("WARNING", logger="tasks._stage"):
            assert stage_mod.estimate_seconds(spec, cfg, store) == (0.0, "no cost per unit known")
        assert "costs.json is unreadable" in caplog.text
        caplog.clear()
    for value in ('"fast"', "null", "-1.0", "1e400"):
        stage_mod.default_costs.cache_clear()
        bad.write_text(f'{{"seconds_per_unit": {{"costly": {value}, "other": 0.5}}}}')
        assert stage_mod.estimate_seconds(spec, cfg, store) == (0.0, "no cost per unit known")
        assert stage_mod.default_costs() == {"other": 0.5}
    stage_mod.default_costs.cache_clear()


@pytest.mark.parametrize("preset", [None, "sqlite:////elsewhere/mlflow.db"])
def test_fluent_uri_restores_mlflow_state_and_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, preset: str | None
) -> None:
    """Leaving the scope puts MLflow's fluent URIs, active experiment and environment back
    as they were; in particular it does not pin ``MLFLOW_TRACKING_URI`` to MLflow's default
    (``sqlite:///mlflow.db`` in the working directory), which the settings would then read."""
    import os

    import mlflow
    from mlflow.tracking import fluent

    from tasks.mlflow_logging import fluent_uri
    from tasks.settings import get_settings

    for name in ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI", "MLFLOW_EXPERIMENT_ID"):
        monkeypatch.delenv(name, raising=False)
    if preset:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", preset)
    monkeypatch.chdir(tmp_path)
    before = get_settings().mlflow_tracking_uri
    inside = f"sqlite:///{tmp_path}/store/mlflow.db"
    with fluent_uri(inside, "42"):
        assert mlflow.get_tracking_uri() == mlflow.get_registry_uri() == inside
        assert fluent._active_experiment_id == "42"
    assert os.environ.get("MLFLOW_TRACKING_URI") == preset
    assert "MLFLOW_REGISTRY_URI" not in os.environ
    assert "MLFLOW_EXPERIMENT_ID" not in os.environ
    assert fluent._active_experiment_id is None
    assert get_settings().mlflow_tracking_uri == before
    assert list(tmp_path.iterdir()) == []


def _tiny(cfg: ExperimentConfig, upstream: object, progress: object) -> StageOutput:
    return StageOutput(tables={"t": pd.DataFrame({"x": [1.0]})})


TINY = StageSpec(name="tiny", version=1, reads=("rto",), compute=_tiny)


@pytest.mark.flow
def test_stage_task_runs_carry_the_flow_runs_tags_but_its_liveness_tag(
    prefect_harness: None, cfg: ExperimentConfig, store: ArtifactStore
) -> None:
    """The liveness tag marks flow runs only: a tagged task run costs an API round trip
    for tag concurrency slots. A user's own tag still reaches the task runs."""
    import prefect
    from prefect import flow, get_client
    from prefect.client.schemas.filters import TaskRunFilter, TaskRunFilterFlowRunId

    from tasks._prefect import stage_task
    from tasks.prefect_server import ALIVE_TAG_PREFIX

    tiny = stage_task(TINY)

    @flow
    def one_call_one_submit() -> str:
        from prefect.runtime import flow_run

        tiny(cfg)
        tiny.submit(cfg, refresh=True).result()
        return str(flow_run.id)

    alive = ALIVE_TAG_PREFIX + "test"
    with prefect.tags(alive, "user-tag"):
        flow_run_id = one_call_one_submit()
    with get_client(sync_client=True) as client:
        parent = client.read_flow_run(flow_run_id)
        runs = client.read_task_runs(
            task_run_filter=TaskRunFilter(flow_run_id=TaskRunFilterFlowRunId(any_=[parent.id]))
        )
    assert {alive, "user-tag"} <= set(parent.tags)
    assert len(runs) == 2
    for run in runs:
        assert run.tags == ["user-tag"], run.name


def _counting(cfg: ExperimentConfig, upstream: object, progress: object) -> StageOutput:
    for done in range(1, 4):
        progress(done, 3)  # type: ignore[operator]
    return StageOutput(tables={"t": pd.DataFrame({"x": [1.0]})})


COUNTING = StageSpec(name="counting", version=1, reads=("rto",), compute=_counting)


@pytest.mark.parametrize("mode", ["log", "bar"])
def test_a_stages_progress_is_a_bar_or_log_lines(
    mode: str,
    cfg: ExperimentConfig,
    store: ArtifactStore,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``ILCIRL_PROGRESS=log`` (a local sweep's workers): a log line per interval and no
    bar, the last step left to the line that says the stage was stored; else a bar."""
    import logging

    import tasks._run
    from tasks._run import run_stage

    monkeypatch.setenv("ILCIRL_PROGRESS", mode)
    monkeypatch.setattr(tasks._run, "LOG_EVERY_S", 0.0)
    caplog.set_level(logging.INFO)
    run = run_stage(COUNTING, cfg, {}, store=store)
    lines = [r.getMessage() for r in caplog.records if "/3 (" in r.getMessage()]
    err = capsys.readouterr().err
    tag = f"counting [{run.manifest['key'][:12]}]"
    if mode == "log":
        assert lines == [f"{tag}: 1/3 (33 %)", f"{tag}: 2/3 (67 %)"] and "it/s" not in err
    else:
        assert lines == [] and "counting: 100%" in err


@pytest.mark.parametrize(("tty", "expected"), [(True, "bar"), (False, "log")])
def test_progress_by_default_is_a_bar_on_a_terminal_and_log_lines_otherwise(
    tty: bool, expected: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Unset (or ``auto``), a bar where standard error is a terminal, log lines where it is
    a file or a pipe (a scheduled run's log); ``bar`` and ``log`` are kept as they are."""
    import io
    import sys

    from tasks._run import progress_mode

    class Err(io.StringIO):
        def isatty(self) -> bool:
            return tty

    monkeypatch.setattr(sys, "stderr", Err())
    monkeypatch.delenv("ILCIRL_PROGRESS", raising=False)
    assert progress_mode() == expected
    monkeypatch.setenv("ILCIRL_PROGRESS", "auto")
    assert progress_mode() == expected
    for mode in ("bar", "log"):
        monkeypatch.setenv("ILCIRL_PROGRESS", mode)
        assert progress_mode() == mode


def test_a_bad_progress_mode_is_refused_before_anything_computes(
    cfg: ExperimentConfig, store: ArtifactStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ilcirl_core.config import ConfigError
    from tasks._run import run_stage

    monkeypatch.setenv("ILCIRL_PROGRESS", "bars")
    with pytest.raises(ConfigError, match=r"ILCIRL_PROGRESS='bars': not a progress mode; the"):
        run_stage(COUNTING, cfg, {}, store=store)
    assert store.keys("counting") == []


def test_the_parent_run_says_whether_it_is_the_pipeline_or_the_exploration(
    cfg: ExperimentConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flows.registry import EXPLORATION, PIPELINE, load_stages
    from flows.store_run import start_parent

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("ILCIRL_MLFLOW_ARTIFACTS", str(tmp_path / "mlruns"))
    tracker = Tracker()
    for names, study in ((PIPELINE, "pipeline"), (EXPLORATION, "exploration")):
        run_id = start_parent(tracker, cfg, str(QUICK), "none", load_stages(names))
        run = tracker.client.get_run(run_id)
        assert run.data.tags["study"] == study and run.data.tags["kind"] == "pipeline"
        assert run.info.run_name == f"{study}-{cfg.name}"


def test_a_task_called_outside_a_prefect_run_publishes_nothing_and_starts_no_server(
    cfg: ExperimentConfig, store: ArtifactStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without a flow or task run there is nothing to attach Prefect artifacts to; creating
    them anyway made Prefect start a temporary server of its own (seconds, and a server
    left for the interpreter's exit to stop)."""
    import prefect.artifacts
    from prefect.server.api.server import SubprocessASGIServer

    from tasks.prefect_artifacts import ProgressArtifact, publish_stage_artifacts

    created: list[dict] = []  # (publishing swallows any error: count the calls instead)
    monkeypatch.setattr(
        prefect.artifacts, "create_markdown_artifact", lambda **k: created.append(k)
    )
    monkeypatch.setattr(prefect.artifacts, "create_link_artifact", lambda **k: created.append(k))
    monkeypatch.setattr(
        prefect.artifacts, "create_progress_artifact", lambda **k: created.append(k)
    )
    monkeypatch.setattr(SubprocessASGIServer, "start", lambda *a, **k: created.append(k))
    manifest = _rto_manifest(cfg)  # the task's whole path, publishing included
    assert publish_stage_artifacts(cfg.name, manifest, "store", store) == []
    progress = ProgressArtifact("quick-rto-progress", "rto")
    progress(1, 2)
    progress.finish()
    assert created == []
