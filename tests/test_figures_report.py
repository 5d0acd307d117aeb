"""Figures (Figs. 4-16) on tiny stage outputs, and the run report from stored artifacts."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import QuadMesh
from matplotlib.colors import same_color
from matplotlib.figure import Figure

from ilcirl_core import figures, stages
from tasks._run import run_stage
from tasks.store import ArtifactStore
from tests.conftest import QUICK
from tests.helpers import config

TINY = (
    "ilc.batches=3",
    "pretrain.episodes=2",
    "pretrain.bc_batches=2",
    "pretrain.bc_epochs=5",
    "online.episodes=3",
)


@pytest.fixture(scope="module")
def tiny():
    """Every stage's output on a tiny quick-config run (core functions only)."""
    from ilcirl_core.stages import run_baseline, run_compare, run_online, run_pretrain

    cfg = config("quick", TINY)
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    ilc = stages.run_ilc_study(cfg, rto.tables, ltv.tables)
    pre = run_pretrain(cfg, rto.tables, ltv.tables)
    onl = run_online(cfg, rto.tables, ltv.tables, pre.blobs, pretrain=pre.tables)
    base = run_baseline(cfg, rto.tables, ltv.tables)
    for out in (ilc, pre, onl, base):
        out.tables["nominal"] = rto.tables["trajectory"]
    return {
        "plant": stages.model_plant(cfg),
        "ilc": ilc,
        "pretrain": pre,
        "online": onl,
        "baseline": base,
        "compare": run_compare(onl.tables, base.tables),
    }


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=50)
    return buf.getvalue()


def _labels(fig: Figure) -> set[str]:
    out = set()
    for ax in fig.axes:
        out |= {ax.get_xlabel(), ax.get_ylabel()}
        if hasattr(ax, "get_zlabel"):
            out.add(ax.get_zlabel())
    return out


def test_ilc_figures_have_axes_units_and_reference(tiny):
    figs = figures.ilc_study_figures(tiny["ilc"].tables, tiny["plant"])
    assert set(figs) == {
        "ilc_C_A_3d",
        "ilc_C_B_3d",
        "ilc_T_3d",
        "ilc_T_J_3d",
        "ilc_F_3d",
        "ilc_mse_tracked",
        "ilc_cost",
    }
    T = figs["ilc_T_3d"]
    assert {"time (h)", "batch", "reactor temperature T (K)"} <= _labels(T)
    ax = T.axes[0]
    # one line per batch + the reference (twice) + the two bound rectangles
    assert len(ax.lines) == 3 + 2 + 2
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["reference", "bounds"]
    # a colour bar names the batch of each colour: the first and last lines' colours
    (bar,) = [a for a in T.axes if a is not ax]
    assert bar.get_ylabel() == "batch"
    (mappable,) = [c for c in bar.collections if isinstance(c, QuadMesh)]  # its colours
    for line, k in ((ax.lines[0], 0), (ax.lines[2], 2)):
        assert same_color(line.get_color(), mappable.to_rgba(k))
    assert {"batch", "MSE of T (K²)"} <= _labels(figs["ilc_mse_tracked"])
    # the bounds drawn are the plant's: the two rectangles sit at the temperature band
    z = sorted({round(float(line.get_data_3d()[2][0]), 6) for line in ax.lines[-2:]})
    assert z == [float(tiny["plant"].x_lb[2]), float(tiny["plant"].x_ub[2])]
    for fig in figs.values():
        assert _png(fig)[:8] == b"\x89PNG\r\n\x1a\n" and len(_png(fig)) > 2000


def test_rl_figures_cover_figs_9_to_16(tiny):
    plant = tiny["plant"]
    pre = figures.pretrain_figures(tiny["pretrain"].tables, plant)
    onl = figures.online_figures(tiny["online"].tables, plant)
    base = figures.baseline_figures(tiny["baseline"].tables, plant)
    comp = figures.comparison_figures(
        tiny["compare"].tables["episodes"], tiny["compare"].tables.get("evaluation"), plant
    )
    assert {"pretrain_T_3d", "pretrain_action_3d", "pretrain_imitation"} <= set(pre)
    assert set(onl) == {"online_theta_3d", "online_action_3d", "online_T_3d"}
    assert set(base) == {"ppo_action_3d", "ppo_T_3d"}
    assert {"mse_comparison", "theta_per_episode", "evaluation_mse"} <= set(comp)
    assert "fusion weight θ (–)" in _labels(onl["online_theta_3d"])
    assert "applied input u (L/s)" in _labels(base["ppo_action_3d"])
    lines = comp["mse_comparison"].axes[0].get_legend().get_texts()
    assert {t.get_text() for t in lines} == {"ilcirl", "ppo", "informer"}
    assert comp["mse_comparison"].axes[0].get_xlabel() == "training episode"
    # the imitation figure: held-out errors beside the training curve, BC's RMSE apart
    left, right = pre["pretrain_imitation"].axes
    assert left.get_ylabel() == "mean |a − u_ILC| (L/s)"
    assert right.get_ylabel() == "BC training RMSE of a vs u_ILC (L/s)"
    legend = [t.get_text() for t in left.get_legend().get_texts()]
    assert {"held-out: PPO (Algorithm 1)", "held-out: behaviour cloning"} <= set(legend)
    bc = tiny["pretrain"].tables["bc_curve"]
    np.testing.assert_array_equal(right.lines[0].get_ydata(), bc["rmse_input"])
    for fig in (*pre.values(), *onl.values(), *base.values(), *comp.values()):
        assert len(_png(fig)) > 2000


def _evaluation(informer_ppo: float) -> pd.DataFrame:
    """Evaluation rows of two methods and two seeds; ilcirl's fused equals its agent."""
    rows = []
    for seed in (0, 1):
        for ep in (0, 5, 10):
            mse = {"fused": 1.0 / (ep + 1), "agent_alone": 1.0 / (ep + 1)}
            rows += [("ilcirl", seed, ep, m, v) for m, v in mse.items()]
            rows += [("ilcirl", seed, ep, "informer_alone", 0.5)]
            rows += [
                ("ppo", seed, ep, "agent_alone", 50.0),
                ("ppo", seed, ep, "informer_alone", informer_ppo),
            ]
    return pd.DataFrame(rows, columns=["method", "seed", "train_episode", "mode", "mse_tracked"])


def test_evaluation_figure_draws_shared_series_once_and_every_line_apart():
    fig = figures._evaluation_figure(_evaluation(0.5), "MSE of T (K²)")
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == [
        "ilcirl, fused",
        "ilcirl, agent alone",
        "ppo, agent alone",
        "informer alone (same for ilcirl, ppo)",
    ]
    looks = {(ln.get_color(), ln.get_linestyle(), ln.get_marker()) for ln in ax.lines}
    assert len(looks) == len(ax.lines) == 4
    assert ax.get_xlabel().startswith("training episodes completed before the evaluation")
    # informer series that differ are both drawn
    fig = figures._evaluation_figure(_evaluation(0.6), "MSE of T (K²)")
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert {"ilcirl, informer alone", "ppo, informer alone"} <= set(labels)


def test_report_table_has_no_columns_name_header():
    from flows.report import _table

    wide = pd.DataFrame({"method": ["a", "b"], "metric": ["m", "m"], "mean": [1.0, 2.0]})
    wide = wide.pivot_table(index="metric", columns="method", values="mean").reset_index()
    page = _table(wide)
    assert re.findall(r"<th>([^<]*)</th>", page) == ["metric", "a", "b"]


def test_report_regenerates_from_artifacts_alone(tmp_path: Path, monkeypatch, caplog):
    from flows.registry import load_stages
    from flows.report import ReportError, build_report

    monkeypatch.setenv("ILCIRL_ARTIFACT_ROOT", str(tmp_path / "artifacts"))
    store = ArtifactStore(tmp_path / "artifacts")
    cfg = config("quick", TINY)
    manifests = {}
    for st in load_stages():
        up = {u: manifests[u] for u in st.spec.upstream}
        manifests[st.spec.name] = run_stage(st.spec, cfg, up, store=store, progress=False).manifest
    cfg_file = tmp_path / "tiny.yaml"
    cfg_file.write_text(QUICK.read_text() + "\n")
    overrides = list(TINY)
    page = build_report(str(cfg_file), overrides, tmp_path / "a.html")

    # with the one place that computes stages sabotaged, the report regenerates identically
    import tasks._run

    def boom(*a, **k):
        raise AssertionError("the report recomputed a stage")

    monkeypatch.setattr(tasks._run, "_compute_and_store", boom)
    again = build_report(str(cfg_file), overrides, tmp_path / "b.html")
    strip = lambda s: re.sub(r"generated [^<]* from", "", s)  # noqa: E731
    assert strip(page.read_text()) == strip(again.read_text())
    text = page.read_text()
    for title in ("RTO result (Eq. 56)", "ILC convergence", "IL-CIRL vs plain PPO"):
        assert title in text
    K = cfg.ilc.batches  # the summary's batches, and no batch the study did not run
    shown = sorted({b for b in (0, 1, 2, 5, 10) if b < K} | {K - 1})
    assert f"ILC convergence (batches {', '.join(map(str, shown))})" in text
    assert text.count("data:image/png;base64,") >= 15
    # the compare table's header has no pivot's columns name over an empty column
    compare = text[text.index("IL-CIRL vs plain PPO") :]
    assert re.findall(r"<th>([^<]*)</th>", compare)[:2] == ["metric", "window"]
    # nothing stored for another config: a clear error, no computation
    with pytest.raises(ReportError, match="no stage of"):
        build_report(str(cfg_file), ["seed=99", "plant.CB_sp=0.57"], tmp_path / "c.html")
    # into a folder: named after the config and its overrides' values, so another set of
    # overrides gets a file of its own; stages that are not stored are named in a warning
    folder = tmp_path / "reports"
    folder.mkdir()
    into = build_report(str(cfg_file), overrides, folder)
    assert into.parent == folder and re.fullmatch(r"config-quick-[0-9a-f]{8}\.html", into.name)
    assert strip(into.read_text()) == strip(page.read_text())
    # a folder that does not exist yet, written with a trailing /: created, the same name
    fresh = build_report(str(cfg_file), overrides, f"{tmp_path / 'new' / 'reports'}/")
    assert fresh.parent == tmp_path / "new" / "reports" and fresh.name == into.name
    caplog.clear()
    other = build_report(str(cfg_file), [*overrides, "online.episodes=4"], folder)
    assert other.parent == folder and other.name != into.name
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "ilcirl.report"]
    assert warning.startswith("3 of 7 stages are not in the artifact store (online, baseline,")


def test_a_report_of_a_sweep_run_says_what_the_run_is(tmp_path: Path, monkeypatch):
    from flows.report import ReportError, build_report
    from tasks.tracking import Tracker

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("ILCIRL_MLFLOW_ARTIFACTS", str(tmp_path / "mlruns"))
    tracker = Tracker()
    run = tracker.client.create_run(tracker.experiment_id(), tags={"kind": "sweep"})
    with pytest.raises(ReportError, match="is a sweep run, not a pipeline run"):
        build_report(run.info.run_id[:10])
    with pytest.raises(ReportError, match="matches 0 pipeline runs"):
        build_report("0123456789abcdef")
