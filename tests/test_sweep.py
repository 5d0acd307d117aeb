"""The sweep flow: a 2-seed × 2-scenario grid on a local Dask cluster of 2 workers."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from flows.registry import load_stages, stage_keys
from flows.sweep import SweepError, branch_configs, run_sweep, summarize
from tasks._stage import default_store
from tasks.settings import get_settings
from tests.conftest import QUICK

SMALL = ("ilc.batches=4", "pretrain.episodes=2", "pretrain.bc_batches=3", "online.episodes=4")


def test_bad_grid_fails_before_any_compute():
    with pytest.raises(SweepError, match=r"unknown scenario\(s\) \['nope'\]"):
        branch_configs(str(QUICK), ["paper", "nope"], [0])
    with pytest.raises(SweepError, match="at least one seed"):
        branch_configs(str(QUICK), ["paper"], [])
    with pytest.raises(SweepError, match=r"seed\(s\) \[0\] given more than once"):
        branch_configs(str(QUICK), ["paper"], [0, 1, 0])
    with pytest.raises(SweepError, match=r"scenario\(s\) \['paper'\] given more than once"):
        branch_configs(str(QUICK), ["paper", "stationary", "paper"], [0])
    with pytest.raises(SweepError, match=r"seeds \[-1\]: a seed is an integer >= 0"):
        branch_configs(str(QUICK), ["paper"], [0, -1])


def test_dask_notes_are_kept_off_only_while_a_sweep_runs(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import distributed  # noqa: F401  (sets the level of its loggers on import)

    from flows.sweep import dask_notes_quiet

    caplog.set_level(logging.INFO)
    before = logging.getLogger("distributed").level
    runner = logging.getLogger("prefect.task_runner.dask")
    link = "The Dask dashboard is available at http://127.0.0.1:8787/status"
    with dask_notes_quiet():
        logging.getLogger("distributed.batched").info("Batched Comm Closed")
        logging.getLogger("distributed.scheduler").info("Register worker")
        logging.getLogger("distributed.nanny").warning("a real problem")
        logging.getLogger("ilcirl.sweep").info("our own notes still show")
        runner.info(link)  # the local cluster has no dashboard
        runner.info("Connecting to an existing Dask cluster")
    with dask_notes_quiet(local=False):
        runner.info(link)  # a remote scheduler may have one
    logging.getLogger("distributed.scheduler").info("after the sweep")
    runner.info(link)
    assert logging.getLogger("distributed").level == before
    assert [r.getMessage() for r in caplog.records] == [
        "a real problem",
        "our own notes still show",
        "Connecting to an existing Dask cluster",
        link,
        "after the sweep",
        link,
    ]


def test_branches_differ_only_where_the_scenario_says():
    b = {
        (x.scenario, x.seed): x.cfg
        for x in branch_configs(str(QUICK), ["paper", "mismatch", "stationary"], [0, 3])
    }
    assert b[("mismatch", 0)].disturbance.plant_overrides == {"kinetics_scale": 1.05}
    assert b[("stationary", 3)].disturbance.random_walk is False
    assert b[("paper", 3)].seed == 3 and b[("paper", 3)].online.seeds == (3,)
    # the shared stages have one key for every branch
    stages = load_stages()
    keys = {k: stage_keys(stages, c) for k, c in b.items()}
    assert len({v["rto"] for v in keys.values()}) == 1
    assert len({v["ltv"] for v in keys.values()}) == 1
    assert len({v["ilc_study"] for v in keys.values()}) == len(b)


def test_summary_statistics_are_over_seeds():
    rows = pd.DataFrame(
        {
            "scenario": "s",
            "seed": [0, 1, 2, 3],
            "method": "m",
            "metric": "mse_T",
            "window": "last_100",
            "value": [4.0, 1.0, 3.0, 2.0],
        }
    )
    s = summarize(rows).iloc[0]
    assert (s["median"], s["min"], s["max"], s["n_seeds"]) == (2.5, 1.0, 4.0, 4)
    assert s["iqr"] == pytest.approx(
        np.quantile([1, 2, 3, 4], 0.75) - np.quantile([1, 2, 3, 4], 0.25)
    )


def test_shared_stages_failing_ahead_of_the_flow_are_only_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The flow's own tasks compute them again (and fail in Prefect if they fail); the
    worker is not warmed up (its tasks import what they need)."""
    from distributed import LocalCluster

    import flows.sweep
    from flows.sweep import SharedAhead

    warmed: list[list[str]] = []
    monkeypatch.setattr(flows.sweep, "warm_workers", lambda client, ws: warmed.append(ws))
    (tmp_path / "file").write_text("not a folder")
    cfg = branch_configs(str(QUICK), ["paper"], [0])[0].cfg
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster:
        ahead = SharedAhead(cluster, cfg, str(tmp_path / "file" / "artifacts"))
        with caplog.at_level(logging.WARNING, logger="ilcirl.sweep"):
            assert ahead.result() == []
        ahead.close()
    assert "the shared stages failed ahead of the flow" in caplog.text
    assert warmed == []


def test_the_worker_that_computed_the_shared_stages_is_warmed_up_after_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Only that worker, and only once its stages are stored (it ran no task then)."""
    from distributed import LocalCluster

    import flows.sweep
    from flows.sweep import SHARED, SharedAhead
    from tasks.store_url import open_store

    store_url = str(tmp_path / "artifacts")
    warmed: list[tuple[list[str], list[str]]] = []

    def record(client: object, workers: list[str]) -> None:
        warmed.append((workers, open_store(store_url).keys("ltv")))

    monkeypatch.setattr(flows.sweep, "warm_workers", record)
    cfg = branch_configs(str(QUICK), ["paper"], [0])[0].cfg
    with LocalCluster(n_workers=2, processes=False, dashboard_address=None) as cluster:
        ahead = SharedAhead(cluster, cfg, store_url)
        done = ahead.result()
    assert [d["stage"] for d in done] == list(SHARED)
    assert len(warmed) == 1
    workers, ltv_keys = warmed[0]
    assert workers == [ahead.first] and ltv_keys == [done[-1]["key"]]


def test_a_workers_warm_up_imports_everything_in_its_event_loop() -> None:
    """When the coroutine a worker's event loop runs returns, Prefect's task engine, the
    stage tasks and the stage code are all imported (by the loop itself, not by a thread
    still at work): nothing of a worker imports in two threads at once."""
    import subprocess
    import sys

    code = (
        "import asyncio, sys\n"
        "from flows.sweep_workers import warm_in_loop\n"
        "assert 'prefect' not in sys.modules and 'torch' not in sys.modules\n"
        "asyncio.run(warm_in_loop())\n"
        "print([m for m in ('prefect.task_engine', 'prefect_dask', 'tasks.online', 'torch', "
        "'stable_baselines3', 'casadi') if m not in sys.modules])\n"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.slow
@pytest.mark.flow
def test_sweep_on_two_dask_workers(
    prefect_harness, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.setenv("ILCIRL_ARTIFACT_ROOT", str(tmp_path / "artifacts"))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("ILCIRL_MLFLOW_ARTIFACTS", str(tmp_path / "mlruns"))
    scenarios, seeds = ["paper", "stationary"], [0, 1]
    res = run_sweep(str(QUICK), scenarios, seeds, overrides=SMALL, workers=2)
    out = Path(res["output"])
    summary = pd.read_parquet(out / "summary.parquet")
    store = default_store()
    # the shared stages were computed once for the four branches, on a worker before the
    # flow started; the flow's tasks of them read them from the store
    assert len(store.keys("rto")) == 1 and len(store.keys("ltv")) == 1
    facts = json.loads((out / "sweep.json").read_text())
    assert [(d["stage"], d["source"]) for d in facts["shared_ahead"]] == [
        ("rto", "computed"),
        ("ltv", "computed"),
    ]
    assert {d["key"] for d in facts["shared_ahead"]} == {
        store.keys("rto")[0],
        store.keys("ltv")[0],
    }
    for states in facts["states"].values():
        assert (states["rto"], states["ltv"], states["online"]) == ("FromStore",) * 2 + (
            "Computed",
        )
    assert len(store.keys("compare")) == 4
    # the summary agrees with the per-run artifacts it was built from
    stages = load_stages()
    for sc in scenarios:
        vals = []
        for b in branch_configs(str(QUICK), [sc], seeds, SMALL):
            key = stage_keys(stages, b.cfg)["compare"]
            found = store.lookup("compare", key)
            assert found.status == "hit"
            comp = store.load_tables(found.manifest)["comparison"]
            row = comp[
                (comp["method"] == "ilcirl")
                & (comp["metric"] == "mse_tracked")
                & (comp["window"] == "last_100")
            ]
            vals.append(float(row["mean"].iloc[0]))
        got = summary[
            (summary["scenario"] == sc)
            & (summary["method"] == "ilcirl")
            & (summary["metric"] == "mse_tracked")
            & (summary["window"] == "last_100")
        ]
        assert got["median"].iloc[0] == pytest.approx(float(np.median(vals)), rel=1e-12)
        assert got["min"].iloc[0] == pytest.approx(min(vals), rel=1e-12)
        assert got["max"].iloc[0] == pytest.approx(max(vals), rel=1e-12)
        assert int(got["n_seeds"].iloc[0]) == 2
    assert sorted(p.name for p in (out / "figures").glob("*.png")) == [
        "mse_paper.png",
        "mse_stationary.png",
    ]
    # MLflow: one sweep parent with an ilc_study and a compare child per branch
    from mlflow.tracking import MlflowClient

    client = MlflowClient(get_settings().mlflow_tracking_uri)
    exp = client.get_experiment_by_name(get_settings().experiment)
    parent = client.get_run(res["mlflow_run_id"])
    assert parent.data.tags["kind"] == "sweep"
    children = client.search_runs(
        [exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'"
    )
    assert len(children) == 8
    assert {c.data.tags["branch"] for c in children} == {
        f"{sc}/seed{s}" for sc in scenarios for s in seeds
    }
    assert res["from_store"] is False
    # again: every stage is stored, so no Prefect and no Dask; the same summary and record
    import prefect.flows

    def no_flow(*a: object, **k: object) -> None:
        raise AssertionError("a fully stored sweep ran its Prefect flow")

    monkeypatch.setattr(prefect.flows.Flow, "__call__", no_flow)
    again = run_sweep(str(QUICK), scenarios, seeds, overrides=SMALL, workers=2)
    assert again["from_store"] is True and again["output"] == res["output"]
    pd.testing.assert_frame_equal(pd.read_parquet(out / "summary.parquet"), summary)
    facts = json.loads((out / "sweep.json").read_text())
    assert facts["from_store"] is True
    assert {s for states in facts["states"].values() for s in states.values()} == {"FromStore"}
    second = client.get_run(again["mlflow_run_id"])
    assert second.data.tags["kind"] == "sweep" and second.info.status == "FINISHED"
    children = client.search_runs(
        [exp.experiment_id], f"tags.`mlflow.parentRunId` = '{second.info.run_id}'"
    )
    assert len(children) == 8


def _eval_rows(episode: int, agent_mse: float, agent_cost: float) -> list[dict]:
    return [
        {"method": "ilcirl", "train_episode": episode, "mode": mode, "mse_tracked": mse,
         "econ_cost": cost, "violations_sum": 0.0, "fallbacks_sum": fall}
        for mode, mse, cost, fall in (
            ("agent_alone", agent_mse, agent_cost, 0.0),
            ("informer_alone", 0.5, 2.0, 0.0),
            ("fused", 9.0, 9.0, 3.0),
        )
    ]  # fmt: skip


def test_handover_compares_the_stored_and_the_last_agent_with_the_informer():
    from flows.sweep_summary import handover_rows

    online = {
        "evaluation": pd.DataFrame(_eval_rows(0, 0.25, 2.02) + _eval_rows(100, 1.5, 2.2)),
        "promotion": pd.DataFrame([{"method": "ilcirl", "episode": 0}]),
        "continuation": pd.DataFrame(
            [
                {
                    "method": "ilcirl",
                    "mode": m,
                    "mse_tracked": v,
                    "econ_cost": c,
                    "violations": viol,
                    "fallbacks": 0.0,
                }
                for m, v, c, viol in (
                    ("agent_alone", 0.2, 1.0, 1.0),
                    ("agent_alone", 0.4, 1.0, 0.0),
                    ("last_agent_alone", 3.0, 1.1, 0.0),
                    ("informer_alone", 0.6, 1.0, 0.0),
                )
            ]
        ),
    }
    r = handover_rows(online).set_index(["method", "metric"])["value"]
    assert r["handover_stored_fresh", "mse_ratio"] == pytest.approx(0.25 / 0.5)
    assert r["handover_stored_fresh", "cost_excess_pct"] == pytest.approx(1.0)
    assert r["handover_last_fresh", "mse_ratio"] == pytest.approx(1.5 / 0.5)
    assert r["handover_stored_fresh", "promoted_episode"] == 0
    assert r["handover_stored_continuation", "mse_ratio"] == pytest.approx(0.3 / 0.6)
    assert r["handover_stored_continuation", "violations"] == 1.0
    assert r["handover_last_continuation", "mse_ratio"] == pytest.approx(3.0 / 0.6)
    assert r["handover_last_continuation", "cost_excess_pct"] == pytest.approx(10.0)


def test_closing_a_local_cluster_drops_only_the_note_of_a_killed_slow_worker(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from flows.sweep import close_local_cluster

    nanny = logging.getLogger("distributed.nanny")

    class Closing:
        def close(self) -> None:
            nanny.warning("Worker process still alive after 4.0 seconds, killing")
            nanny.warning("a real problem")

    caplog.set_level(logging.INFO)
    close_local_cluster(Closing())
    nanny.warning("Worker process still alive after 4.0 seconds, killing")  # not closing
    assert [r.getMessage() for r in caplog.records] == [
        "a real problem",
        "Worker process still alive after 4.0 seconds, killing",
    ]


def test_a_local_workers_prefect_lines_look_like_the_cli_s(monkeypatch: pytest.MonkeyPatch) -> None:
    """The environment a local sweep's workers get makes Prefect's console formatter
    (loaded from its logging config, as a worker does) write what the CLI's does."""
    from prefect.logging.configuration import DEFAULT_LOGGING_SETTINGS_PATH, load_logging_config
    from prefect.logging.formatters import PrefectFormatter

    from flows.sweep import _local_cluster_kwargs
    from tasks.settings import LOG_FORMAT

    for name, value in _local_cluster_kwargs(2)["env"].items():
        monkeypatch.setenv(name, value)
    spec = load_logging_config(DEFAULT_LOGGING_SETTINGS_PATH)["formatters"]["standard"]
    prefect_style = PrefectFormatter(**{k: v for k, v in spec.items() if k != "()"})
    for extra in ({}, {"task_run_id": "t", "task_run_name": "rto-v2"}, {"flow_run_id": "f"}):
        record = logging.LogRecord(
            "prefect.task_runs", logging.INFO, __file__, 1, "rto", None, None
        )
        record.__dict__.update(extra, flow_run_name="sweep")
        assert prefect_style.format(record) == logging.Formatter(LOG_FORMAT).format(record)
