"""The pipeline flow end to end: under the session Prefect harness, and as commands."""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from flows.cli import build_deployment
from flows.pipeline import pipeline
from flows.registry import PIPELINE, PipelineError, load_stages, plan, upstream_map
from ilcirl_core.config import load_config
from tasks._stage import default_store
from tasks.artifact import sha256_file
from tasks.prefect_server import _is_empty_and_migrated
from tasks.settings import Settings, get_settings
from tasks.store import ArtifactStore
from tests.cli_runs import assert_exits_promptly, run_cli
from tests.conftest import QUICK, QUICK_SMALL


@pytest.fixture(scope="module")
def flow_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Settings]:
    """A private artifact store and MLflow store for this module's flow runs."""
    root = tmp_path_factory.mktemp("flow")
    mp = pytest.MonkeyPatch()
    mp.setenv("ILCIRL_ARTIFACT_ROOT", str(root / "artifacts"))
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root}/mlflow.db")
    mp.setenv("ILCIRL_MLFLOW_ARTIFACTS", str(root / "mlruns"))
    yield get_settings()
    mp.undo()


def _client(settings: Settings):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(settings.mlflow_tracking_uri)
    return client, client.get_experiment_by_name(settings.experiment).experiment_id


def _children(client, exp_id: str, parent_id: str) -> dict[str, object]:
    runs = client.search_runs([exp_id], f"tags.`mlflow.parentRunId` = '{parent_id}'")
    names = [r.info.run_name for r in runs]
    assert sorted(names) == sorted(set(names)), f"duplicate child runs: {names}"
    return {r.info.run_name: r for r in runs}


def test_plan_only_and_refresh() -> None:
    names = ["a", "b", "c"]
    assert plan(names, None, None) == {"a": "run", "b": "run", "c": "run"}
    assert plan(names, None, "b") == {"a": "run", "b": "refresh", "c": "refresh"}
    assert plan(names, "b", None) == {"a": "skip", "b": "run", "c": "skip"}
    assert plan(names, "c", "a") == {"a": "skip", "b": "skip", "c": "refresh"}
    assert plan(names, until="b") == {"a": "run", "b": "run", "c": "skip"}
    assert plan(names, refresh="a", until="a") == {"a": "refresh", "b": "skip", "c": "skip"}
    with pytest.raises(PipelineError, match=r"--only 'x' is not a stage; stages are \['a'"):
        plan(names, "x", None)
    # flags that leave nothing to do, or a refresh that recomputes nothing, are refused
    with pytest.raises(PipelineError, match="--only 'c' with --until 'b': c comes after b"):
        plan(names, only="c", until="b")
    with pytest.raises(PipelineError, match="--refresh 'c' with --until 'b': neither c nor"):
        plan(names, refresh="c", until="b")
    with pytest.raises(PipelineError, match="--refresh 'b' with --only 'a': neither b nor"):
        plan(names, only="a", refresh="b")
    assert plan(names, only="b", until="b") == {"a": "skip", "b": "run", "c": "skip"}


def test_refresh_recomputes_the_stage_and_what_depends_on_it() -> None:
    """Over the pipeline's own graph: a stage nothing reads is recomputed alone; one the
    RL stages read takes them along, and never a stage beside it."""
    graph = upstream_map(load_stages(PIPELINE))
    recomputed = {
        name: sorted(
            n
            for n, a in plan(list(PIPELINE), refresh=name, upstream=graph).items()
            if a == "refresh"
        )
        for name in PIPELINE
    }
    assert recomputed["ilc_study"] == ["ilc_study"]
    assert recomputed["baseline"] == ["baseline", "compare"]
    assert recomputed["pretrain"] == ["compare", "online", "pretrain"]
    assert recomputed["online"] == ["compare", "online"]
    assert recomputed["rto"] == sorted(PIPELINE)  # everything reads rto, directly or not
    for name, stages in recomputed.items():  # each one recomputed reads one recomputed
        assert all(set(graph[s]) & set(stages) for s in stages if s != name)
        rest = set(PIPELINE) - set(stages)  # and none left reads one
        assert not any(set(graph[s]) & set(stages) for s in rest)


@pytest.mark.flow
@pytest.mark.slow
def test_pipeline_twice_then_all_cached_and_tracked(
    prefect_harness: None, flow_env: Settings
) -> None:
    cfg = load_config(QUICK)
    first = pipeline(config_path=str(QUICK))
    second = pipeline(config_path=str(QUICK))
    assert [first["stages"][s]["state"] for s in PIPELINE] == ["Computed"] * len(PIPELINE)
    assert [second["stages"][s]["state"] for s in PIPELINE] == ["FromStore"] * len(PIPELINE)
    assert first["stages"]["ltv"]["key"] == second["stages"]["ltv"]["key"]
    store = default_store()
    assert store.root == flow_env.artifact_root
    for s in PIPELINE:
        assert store.lookup(s, first["stages"][s]["key"]).status == "hit"

    client, exp_id = _client(flow_env)
    parents = client.search_runs([exp_id], "tags.kind = 'pipeline'")
    assert {p.info.run_id for p in parents} == {first["parent_run_id"], second["parent_run_id"]}
    for result, cache_hit in ((first, "false"), (second, "true")):
        parent = client.get_run(result["parent_run_id"])
        assert parent.info.status == "FINISHED"
        assert parent.data.tags["config_hash"] == cfg.config_hash()
        assert len(parent.data.tags["git_commit"].split("+")[0]) == 40
        assert parent.data.tags["prefect_flow_run_id"] not in ("", "none")
        assert parent.data.params["ilc.batches"] == str(cfg.ilc.batches)
        children = _children(client, exp_id, result["parent_run_id"])
        assert set(children) == set(PIPELINE)
        for s, child in children.items():
            assert child.data.tags["cache_hit"] == cache_hit
            assert child.data.tags["artifact_key"] == result["stages"][s]["key"]
        rto_run, ltv_run = children["rto"], children["ltv"]
        assert {"objective", "product_final", "tracked_max"} <= set(rto_run.data.metrics)
        assert rto_run.data.params["rto.tol"] == str(cfg.rto.tol)
        assert "ilc.batches" not in rto_run.data.params  # only the fields the stage reads
        assert 0 < ltv_run.data.metrics["rel_error_max"] < 1
    # the run report links each stage to its MLflow run page, machine-learning view
    from flows.report import build_report

    page = build_report(first["parent_run_id"]).read_text()
    for s, child in _children(client, exp_id, first["parent_run_id"]).items():
        link = f"#/experiments/{exp_id}/runs/{child.info.run_id}?workflowType=machine_learning"
        assert link in page, s
    arts = {
        a.path
        for a in client.list_artifacts(
            _children(client, exp_id, first["parent_run_id"])["rto"].info.run_id, "tables"
        )
    }
    assert arts == {"tables/trajectory.parquet", "tables/summary.parquet", "tables/series.parquet"}


@pytest.mark.flow
def test_refresh_only_and_until(prefect_harness: None, flow_env: Settings) -> None:
    later = PIPELINE[2:]  # stages after ltv: skipped by until="ltv"
    pipeline(config_path=str(QUICK), until="ltv")  # cached after the test above
    refreshed = pipeline(config_path=str(QUICK), refresh="ltv", until="ltv")
    assert refreshed["stages"]["rto"]["state"] == "FromStore"
    assert refreshed["stages"]["ltv"]["state"] == "Recomputed"
    assert [refreshed["stages"][s]["state"] for s in later] == ["Skipped"] * len(later)
    only = pipeline(config_path=str(QUICK), only="ltv")
    assert only["stages"]["rto"]["state"] == "Skipped"
    assert only["stages"]["ltv"]["state"] == "FromStore"
    with pytest.raises(PipelineError, match=r"ltv needs the artifacts of \['rto'\]"):
        pipeline(config_path=str(QUICK), overrides=["rto.tol=1e-7"], only="ltv")


@pytest.mark.flow
def test_scheduled_deployment_has_the_requested_cron(prefect_harness: None) -> None:
    """Checked on the deployment object, then registered on the harness's temporary Prefect
    server and read back from its API. Firing on schedule needs `prefect server start` (the
    scheduler service), which CI does not run."""
    from prefect import get_client

    dep = build_deployment(QUICK, ["ilc.batches=3"], cron="*/15 * * * *", name="every-15")
    assert [s.schedule.cron for s in dep.schedules] == ["*/15 * * * *"]
    assert dep.parameters == {"config_path": str(QUICK), "overrides": ["ilc.batches=3"]}
    dep_id = dep.apply()
    with get_client(sync_client=True) as client:
        stored = client.read_deployment(dep_id)
    assert stored.name == "every-15"
    assert [s.schedule.cron for s in stored.schedules] == ["*/15 * * * *"]
    with pytest.raises(ValueError, match="not a valid cron"):
        build_deployment(QUICK, cron="every tuesday")


# ------------------------------------------------------------- stages side by side
def _intervals(log: str) -> dict[str, tuple[float, float]]:
    """``stage: (start, end)`` of the stages a run computed in its stage processes (a log
    line may follow a progress bar's text on the same terminal line)."""
    import datetime as dt
    import re

    line = re.compile(
        r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) INFO \S+: (\w+) \[[0-9a-f]{12}\]: "
        r"(computing in a stage process|computed in)"
    )
    start, end = {}, {}
    for m in line.finditer(log):
        when = dt.datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S,%f").timestamp()
        (start if m[3].startswith("computing") else end)[m[2]] = when
    return {s: (start[s], end[s]) for s in start if s in end}


@pytest.mark.slow
def test_side_by_side_equals_one_after_the_other_and_a_warm_run_needs_no_prefect(
    tmp_path: Path,
) -> None:
    """The pipeline with two stage processes leaves the artifacts of the sequential run
    (same keys; same files but for wall-clock times), its independent stages did overlap,
    and a run that finds everything in the store records itself without Prefect. Both
    computing runs end promptly after their summary, which names their run report."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "PREFECT_", "MLFLOW_"))
    }
    args = ["run", "--config", str(QUICK)]
    args += [arg for o in QUICK_SMALL for arg in ("--set", o)]
    logs = {}
    env["ILCIRL_CACHE_DIR"] = str(tmp_path / "cache")  # the first run keeps the template
    for workers in ("1", "2"):
        run_env = env | {"ILCIRL_DATA_DIR": str(tmp_path / workers), "ILCIRL_WORKERS": workers}
        res = run_cli(args, run_env)
        logs[workers] = res.output
        assert_exits_promptly(res)
        (page,) = [
            ln[len("run report ") :]
            for ln in res.output.splitlines()
            if ln.startswith("run report ")
        ]
        assert Path(page.strip()).is_file()
    assert "side by side" not in logs["1"]
    # the first run kept its server's start time on this machine; the second's plan adds it
    started = float((tmp_path / "cache" / "prefect-start-seconds.txt").read_text())
    assert 0 < started < 600
    assert "to start Prefect's temporary server (its last start on this machine)" in logs["2"]
    # the second fresh data folder's Prefect database: a copy of the one the first migrated
    # and kept as this machine's template (intact, its SHA-256 beside it), with the same
    # block types for its server to serve
    assert "Prefect database: a copy of the migrated empty one" not in logs["1"]
    assert "Prefect database: a copy of the migrated empty one" in logs["2"]
    (template,) = (tmp_path / "cache").glob("prefect-*-empty.db")
    assert _is_empty_and_migrated(template), template
    assert template.with_name(template.name + ".sha256").read_text().strip() == sha256_file(
        template
    )
    blocks = []
    for w in ("1", "2"):
        with contextlib.closing(sqlite3.connect(tmp_path / w / "prefect" / "prefect.db")) as db:
            blocks.append(sorted(r[0] for r in db.execute("SELECT slug FROM block_type")))
    assert blocks[0] == blocks[1] and blocks[0], blocks
    # the stages beside another, in the pipeline's order
    side = "computing ['ilc_study', 'pretrain', 'online', 'baseline', 'compare'] side by side"
    assert f"{side} in 2 processes" in logs["2"]
    spans = _intervals(logs["2"])
    assert {"ilc_study", "pretrain", "online", "baseline", "compare"} <= set(spans)
    overlap = [
        (a, b)
        for a in spans
        for b in spans
        if a < b and spans[a][0] < spans[b][1] and spans[b][0] < spans[a][1]
    ]
    assert overlap, spans

    from tasks.store_diff import diff_stores

    one, two = (ArtifactStore(tmp_path / w / "artifacts") for w in ("1", "2"))
    res = diff_stores(one, two, PIPELINE)
    assert not res.only_a and not res.only_b and len(res.compared) == len(PIPELINE)
    assert res.same, [(d.stage, d.differences) for d in res.compared]

    warm_env = env | {"ILCIRL_DATA_DIR": str(tmp_path / "2")}
    warm = run_cli(args, warm_env, timeout_s=300)
    out = warm.output
    assert warm.returncode == 0, out[-3000:]
    assert "no temporary Prefect server" in out and "temporary Prefect server on" not in out
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / '2'}/mlflow.db")
    exp = client.get_experiment_by_name("ilcirl").experiment_id
    parents = client.search_runs([exp], "tags.kind = 'pipeline'", order_by=["start_time ASC"])
    assert len(parents) == 2 and all(p.info.status == "FINISHED" for p in parents)
    cold, hot = (_children(client, exp, p.info.run_id) for p in parents)
    assert set(hot) == set(PIPELINE)
    for s in PIPELINE:
        assert hot[s].data.tags["cache_hit"] == "true"
        assert hot[s].data.tags["ilcirl.computed_by_run"] == cold[s].info.run_id
        assert cold[s].info.run_id in hot[s].data.tags["mlflow.note.content"]
        manifest = two.lookup(s, hot[s].data.tags["artifact_key"]).manifest
        scalars = {k for k, v in manifest["metrics"].items() if v is not None}
        assert scalars <= set(hot[s].data.metrics)  # the scalars are there to compare runs
    # the per-batch series stays with the computing run (logged once, not per warm run)
    series = "hierarchical/product_error"
    assert len(client.get_metric_history(cold["ilc_study"].info.run_id, series)) > 1
    assert client.get_metric_history(hot["ilc_study"].info.run_id, series) == []
    assert parents[1].data.tags["prefect_flow_run_id"].startswith("none")
