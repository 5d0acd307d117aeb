"""The process settings of a pipeline run (``ILCIRL_WORKERS``) and which stages can run
side by side."""

from __future__ import annotations

import pytest

from flows.registry import EXPLORATION, PIPELINE, load_stages
from ilcirl_core.config import ConfigError, load_config
from tasks._pool import concurrent_stages
from tasks._work import pipeline_workers, seed_workers
from tests.conftest import REPO


def _cfg(seeds: str):  # type: ignore[no-untyped-def]
    return load_config(REPO / "configs" / "quick.yaml", [f"online.seeds={seeds}"])


def test_default_is_the_cores_and_never_more_than_the_seeds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import os

    monkeypatch.delenv("ILCIRL_WORKERS", raising=False)
    cores = len(os.sched_getaffinity(0))
    assert pipeline_workers() == cores
    assert seed_workers(_cfg("[0, 1, 2]")) == min(cores, 3)
    monkeypatch.setenv("ILCIRL_WORKERS", "8")
    assert seed_workers(_cfg("[0, 1, 2]")) == 3
    assert seed_workers(_cfg("[4]")) == 1


@pytest.mark.parametrize("raw", ["0", "-1", "two", "1.5"])
def test_a_bad_value_names_the_variable(monkeypatch: pytest.MonkeyPatch, raw: str) -> None:
    monkeypatch.setenv("ILCIRL_WORKERS", raw)
    with pytest.raises(ConfigError, match="ILCIRL_WORKERS"):
        seed_workers(_cfg("[0, 1]"))


def _graph(names: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    return {st.spec.name: st.spec.upstream for st in load_stages(names)}


def test_the_pipeline_runs_three_branches_side_by_side_after_ltv() -> None:
    graph = _graph(PIPELINE)
    side, width = concurrent_stages(list(PIPELINE), graph)
    assert side == {"ilc_study", "pretrain", "online", "baseline", "compare"}
    assert width == 3  # ilc_study, pretrain -> online, baseline
    # what is in the store does not count: with rto..pretrain stored, online || baseline
    assert concurrent_stages(["online", "baseline", "compare"], graph) == (
        {"online", "baseline"},
        2,
    )
    assert concurrent_stages(["rto", "ltv"], graph) == (set(), 1)


def test_a_chain_of_stages_has_nothing_side_by_side() -> None:
    assert concurrent_stages(list(EXPLORATION), _graph(EXPLORATION)) == (set(), 1)
    assert concurrent_stages([], {}) == (set(), 0)


def _blas_threads(_: int) -> str | None:
    import os

    return os.environ.get("OPENBLAS_NUM_THREADS")


def test_worker_processes_run_blas_on_one_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two processes with two BLAS threads each on two cores wait on each other; the
    workers get one, and this process's environment is left as it was."""
    from ilcirl_core.parallel import run_in_order

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    assert run_in_order(_blas_threads, [0, 1], workers=2) == ["1", "1"]
    import os

    assert os.environ["OPENBLAS_NUM_THREADS"] == "4"


def test_the_longest_chain_goes_first() -> None:
    """pretrain -> online -> compare is the pipeline's critical path: the pool gives
    pretrain a worker before baseline and ilc_study when they wait together."""
    from tasks._pool import critical_paths

    graph = _graph(PIPELINE)
    seconds = {"ilc_study": 2, "pretrain": 40, "online": 50, "baseline": 55, "compare": 1}
    side = ["ilc_study", "pretrain", "online", "baseline", "compare"]
    paths = critical_paths(side, graph, seconds)
    assert paths == {
        "compare": 1,
        "baseline": 56,
        "online": 51,
        "pretrain": 91,
        "ilc_study": 2,
    }
    assert sorted(paths, key=paths.get, reverse=True)[:2] == ["pretrain", "baseline"]


def test_estimated_wall_on_one_process_is_the_sum_and_on_many_the_longest_chain() -> None:
    """The plan's side-by-side estimate: one process runs the stages one after the other;
    with a process for every stage the run lasts as long as its longest chain."""
    from tasks._pool import estimated_wall

    graph = _graph(PIPELINE)
    seconds = {"rto": 3, "ltv": 1, "ilc_study": 2, "pretrain": 40, "online": 50}
    seconds |= {"baseline": 55, "compare": 1}
    names = list(PIPELINE)
    assert estimated_wall(names, graph, seconds, 1) == sum(seconds.values())
    assert estimated_wall(names, graph, seconds, 8) == 3 + 1 + 40 + 50 + 1
    # two processes: pretrain and baseline start together (the two longest chains), then
    # ilc_study when baseline is done, online after pretrain; compare after online
    assert estimated_wall(names, graph, seconds, 2) == 3 + 1 + 40 + 50 + 1
    # stages outside the plan count as done: online and compare alone
    assert estimated_wall(["online", "compare"], graph, seconds, 2) == 51


def test_estimated_wall_keeps_within_the_list_scheduling_bounds() -> None:
    """On random graphs the schedule is never shorter than the longest chain or the work
    per process, and never longer than Graham's bound for list scheduling:
    ``work / m + (1 − 1/m) · longest chain``."""
    import numpy as np

    from tasks._pool import critical_paths, estimated_wall

    rng = np.random.default_rng(7)
    for _ in range(200):
        n, m = int(rng.integers(1, 9)), int(rng.integers(1, 4))
        names = [f"s{i}" for i in range(n)]
        graph = {
            names[i]: tuple(names[j] for j in range(i) if rng.random() < 0.3) for i in range(n)
        }
        secs = {s: float(rng.uniform(0.5, 10.0)) for s in names}
        chain = max(critical_paths(names, graph, secs).values())
        work = sum(secs.values())
        wall = estimated_wall(names, graph, secs, m)
        assert max(chain, work / m) - 1e-9 <= wall <= work / m + (1 - 1 / m) * chain + 1e-9


def test_estimated_wall_names_stages_that_wait_on_each_other() -> None:
    from tasks._pool import estimated_wall

    with pytest.raises(ValueError, match="wait on each other"):
        estimated_wall(["a", "b"], {"a": ("b",), "b": ("a",)}, {"a": 1, "b": 1}, 2)


def test_every_stage_has_a_measured_default_cost() -> None:
    """Without earlier artifacts a stage's estimate is its work times the cost per unit
    ``benchmarks/stage_costs.py`` measured; every stage of the pipeline and the
    exploration has one, positive."""
    from tasks._stage import default_costs

    costs = default_costs()
    for name in (*PIPELINE, *EXPLORATION):
        assert costs[name] > 0, name


def test_critical_path_seconds_chain_the_cost_models(tmp_path) -> None:
    """Each stage's critical path is its own estimate plus the longest path after it, from
    the stages' cost models: what the pool and the sweep's Dask priorities rank by."""
    from flows.registry import critical_path_seconds
    from tasks._stage import estimate_seconds
    from tasks.store import ArtifactStore
    from tests.helpers import config

    cfg, store, stages = config("quick"), ArtifactStore(tmp_path), load_stages(PIPELINE)
    est = {st.spec.name: estimate_seconds(st.spec, cfg, store)[0] for st in stages}
    paths = critical_path_seconds(stages, cfg, store)
    assert paths["compare"] == est["compare"]
    assert paths["online"] == est["online"] + paths["compare"]
    assert paths["pretrain"] == est["pretrain"] + paths["online"]
    assert paths["rto"] == est["rto"] + paths["ltv"]
    assert max(paths, key=paths.get) == "rto"
    among = critical_path_seconds(stages, cfg, store, among={"pretrain", "online"})
    assert among == {"pretrain": est["pretrain"] + est["online"], "online": est["online"]}
