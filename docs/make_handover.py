"""Generate the numbers of ``docs/handover.md`` (issue 7: the hand-over to the agent).

Two sub-commands:

``run``
    For one scenario (``--kinetics-scale``: 1.0 nominal, 1.05 / 0.95 model mismatch, i.e.
    the true plant's k1, k2 scaled while the RTO, the LTV model and the informer keep the
    nominal kinetics) on the paper config: RTO, LTV, pretraining (behaviour cloning feeds
    stage 5), the exploration study (stage 5 with K = 1000 for each ``--log-stds`` value
    and each ``--seeds`` seed, deterministic evaluation every 100 episodes), then for every
    trained agent the agent alone against the informer alone on ``--compare-episodes``
    held-out batches (:func:`ilcirl_core.rl_stages.compare_agent_vs_informer`). Writes CSVs
    to ``docs/handover_data/<scenario>/``.

``pretrained``
    The behaviour-cloned agent before any online episode, alone, against the informer alone
    on the same held-out batches (``compare_pretrained.csv``).

``baseline``
    Stage 6 (plain PPO from scratch and the informer alone) with its evaluation episodes
    (``baseline_*.csv``).

``report``
    Reads those CSVs and prints the markdown tables of ``docs/handover.md``.

Commands used for the hand-over (2 cores shared; one process per scenario; the full list
is at the top of ``docs/handover.md``)::

    .venv/bin/python docs/make_handover.py run --kinetics-scale 1.0
    .venv/bin/python docs/make_handover.py run --kinetics-scale 1.05
    .venv/bin/python docs/make_handover.py run --kinetics-scale 0.95
    .venv/bin/python docs/make_handover.py report
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pandas as pd

from ilcirl_core import agents, rl_stages, stages
from ilcirl_core.config import load_config

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "handover_data"


def scenario_name(scale: float) -> str:
    """Folder name of a scenario: ``nominal`` or ``kinetics<scale>``."""
    return "nominal" if scale == 1.0 else f"kinetics{scale:g}"


def run(args: argparse.Namespace) -> None:
    """Compute one scenario and write its CSVs."""
    out = Path(args.out) / scenario_name(args.kinetics_scale)
    out.mkdir(parents=True, exist_ok=True)
    seeds = ",".join(str(s) for s in args.seeds)
    overrides = [
        f"disturbance.kinetics_scale={args.kinetics_scale}",
        f"online.seeds=[{seeds}]",
        *args.override,
    ]
    cfg = load_config(args.config, overrides)
    t_start = time.perf_counter()
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    with agents.torch_threads(1):
        pre = rl_stages.run_pretrain(cfg, rto.tables, ltv.tables)
    pre.tables["comparison"].to_csv(out / "pretrain_comparison.csv", index=False)
    t_pre = time.perf_counter() - t_start
    study = rl_stages.run_exploration_study(
        cfg, rto.tables, ltv.tables, pre.blobs, list(args.log_stds)
    )
    study.tables["study"].to_csv(out / "study.csv", index=False)
    study.tables["study_seeds"].to_csv(out / "study_seeds.csv", index=False)
    study.tables["evaluation"].to_csv(out / "evaluation.csv", index=False)
    eps = study.tables["episodes"]
    keep = ["log_std_init", "method", "seed", "episode", *rl_stages.COMPARISON_METRICS, "wall_s"]
    eps[[c for c in keep if c in eps]].to_csv(out / "episodes.csv.gz", index=False)
    t_study = time.perf_counter() - t_start - t_pre
    parts = []
    for v in args.log_stds:
        for s in args.seeds:
            blob = study.blobs[f"agent_logstd{v:g}_seed{s}.zip"]
            df = rl_stages.compare_agent_vs_informer(
                cfg, rto.tables, ltv.tables, blob, args.compare_episodes, [s]
            )
            df.insert(0, "log_std_init", float(v))
            parts.append(df)
    pd.concat(parts, ignore_index=True).to_csv(out / "compare.csv", index=False)
    meta = {
        "kinetics_scale": args.kinetics_scale,
        "seeds": list(args.seeds),
        "log_stds": list(args.log_stds),
        "compare_episodes": args.compare_episodes,
        "overrides": overrides,
        "config_hash": cfg.config_hash(),
        "K": cfg.online.episodes,
        "eval_every": cfg.online.eval_every,
        "eval_episodes": cfg.online.eval_episodes,
        "pretrain_method": cfg.pretrain.method,
        "wall_s_rto_ltv_pretrain": t_pre,
        "wall_s_study": t_study,
        "wall_s_total": time.perf_counter() - t_start,
        "finished_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")


def _setup(args: argparse.Namespace, extra: tuple[str, ...] = ()):
    """``(cfg, rto, ltv, pretrain output, out folder)`` of a scenario (pretraining rerun:
    it is seeded and does not depend on ``kinetics_scale``, so it equals ``run``'s)."""
    out = Path(args.out) / scenario_name(args.kinetics_scale)
    out.mkdir(parents=True, exist_ok=True)
    seeds = ",".join(str(s) for s in args.seeds)
    overrides = [
        f"disturbance.kinetics_scale={args.kinetics_scale}",
        f"online.seeds=[{seeds}]",
        *extra,
        *args.override,
    ]
    cfg = load_config(args.config, overrides)
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    with agents.torch_threads(1):
        pre = rl_stages.run_pretrain(cfg, rto.tables, ltv.tables)
    return cfg, rto, ltv, pre, out


def pretrained(args: argparse.Namespace) -> None:
    """The BC-pretrained agent (before any online episode) alone vs the informer alone."""
    cfg, rto, ltv, pre, out = _setup(args)
    df = rl_stages.compare_agent_vs_informer(
        cfg, rto.tables, ltv.tables, pre.blobs["agent.zip"], args.compare_episodes, args.seeds
    )
    df.to_csv(out / "compare_pretrained.csv", index=False)


def baseline(args: argparse.Namespace) -> None:
    """Stage 6 (plain PPO from scratch, informer alone) with its evaluation episodes."""
    cfg, rto, ltv, _, out = _setup(args, (f"online.log_std_init={args.log_std}",))
    t0 = time.perf_counter()
    res = rl_stages.run_baseline(cfg, rto.tables, ltv.tables)
    res.tables["evaluation"].to_csv(out / "baseline_evaluation.csv", index=False)
    res.tables["comparison"].to_csv(out / "baseline_comparison.csv", index=False)
    eps = res.tables["episodes"]
    (out / "baseline_meta.json").write_text(
        json.dumps(
            {
                "log_std_init": args.log_std,
                "seeds": list(args.seeds),
                "fallbacks_total": {
                    m: float(g["fallbacks"].sum()) for m, g in eps.groupby("method")
                },
                "wall_s": time.perf_counter() - t0,
                "finished_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
            },
            indent=2,
        )
        + "\n"
    )


def _md(df: pd.DataFrame, floatfmt: str = "{:.4g}") -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = [floatfmt.format(v) if isinstance(v, float) else str(v) for v in r]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _paired(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Per ``by`` and seed: in how many batches the agent alone beat the informer alone."""
    keys = [*by, "seed", "eval_episode"]
    w = df.pivot_table(index=keys, columns="mode", values="mse_T").reset_index()
    w["agent_better"] = w["agent_alone"] < w["informer_alone"]
    g = w.groupby([*by, "seed"])
    return pd.DataFrame(
        {
            "agent_better": g["agent_better"].sum().astype(int),
            "batches": g.size(),
            "median ratio agent/informer": (w["agent_alone"] / w["informer_alone"])
            .groupby([w[c] for c in [*by, "seed"]])
            .median(),
        }
    ).reset_index()


def report(args: argparse.Namespace) -> None:
    """Print the markdown tables from the CSVs of every scenario found."""
    for folder in sorted(Path(args.out).iterdir()):
        if not (folder / "meta.json").is_file():
            continue
        meta = json.loads((folder / "meta.json").read_text())
        print(f"\n## Scenario `{folder.name}` (kinetics_scale {meta['kinetics_scale']})\n")
        print(
            f"K = {meta['K']}, seeds {meta['seeds']}, evaluation every {meta['eval_every']} "
            f"episodes x {meta['eval_episodes']} batches, compare on "
            f"{meta['compare_episodes']} held-out batches; finished {meta['finished_utc']} "
            f"UTC, wall {meta['wall_s_total']:.0f} s\n"
        )
        pc = pd.read_csv(folder / "pretrain_comparison.csv")
        print("Pretraining (held-out imitation MAE, L/s):\n")
        print(_md(pc[["method", "wall_s", "imitation_mae", "imitation_max"]]))
        st = pd.read_csv(folder / "study_seeds.csv")
        cols = [
            "log_std_init",
            "seed",
            "train_mse_T_first_10",
            "train_mse_T_last_100",
            "eval_agent_alone_mse_T_end",
            "eval_agent_alone_mse_T_best",
            "eval_informer_alone_mse_T_end",
            "eval_agent_alone_CB_final_end",
            "eval_informer_alone_CB_final_end",
            "eval_agent_alone_econ_cost_end",
            "eval_informer_alone_econ_cost_end",
            "train_violations_sum",
            "train_fallbacks_sum",
            "eval_agent_alone_fallbacks_sum_end",
        ]
        print("\nExploration study, per seed (MSE of T in K², end = after K episodes):\n")
        print(_md(st[cols]))
        s = pd.read_csv(folder / "study.csv")
        print("\nExploration study, mean over seeds [min, max]:\n")
        tab = pd.DataFrame(
            {
                "log_std_init": s["log_std_init"],
                "train mse_T first 10": s["train_mse_T_first_10"],
                "train mse_T last 100": [
                    f"{m:.4g} [{a:.4g}, {b:.4g}]"
                    for m, a, b in zip(
                        s["train_mse_T_last_100"],
                        s["train_mse_T_last_100_min"],
                        s["train_mse_T_last_100_max"],
                        strict=True,
                    )
                ],
                "eval agent alone mse_T (end)": [
                    f"{m:.4g} [{a:.4g}, {b:.4g}]"
                    for m, a, b in zip(
                        s["eval_agent_alone_mse_T_end"],
                        s["eval_agent_alone_mse_T_end_min"],
                        s["eval_agent_alone_mse_T_end_max"],
                        strict=True,
                    )
                ],
                "eval informer alone mse_T": s["eval_informer_alone_mse_T_end"],
                "train fallbacks (sum)": s["train_fallbacks_sum"],
            }
        )
        print(_md(tab))
        ev = pd.read_csv(folder / "evaluation.csv")
        piv = ev.pivot_table(
            index=["log_std_init", "train_episode"], columns="mode", values="mse_T", aggfunc="mean"
        ).reset_index()
        print("\nEvaluation during training, MSE of T (K²), mean over seeds:\n")
        print(_md(piv))
        cmp_ = pd.read_csv(folder / "compare.csv")
        g = cmp_.groupby(["log_std_init", "seed", "mode"])
        agg = g.agg(
            mse_T=("mse_T", "mean"),
            mse_T_after_1=("mse_T", lambda x: float(x.iloc[1:].mean())),
            CB_final=("CB_final", "mean"),
            econ_cost=("econ_cost", "mean"),
            violations=("violations", "sum"),
            fallbacks=("fallbacks", "sum"),
        ).reset_index()
        print(
            f"\nAgent alone vs informer alone, {meta['compare_episodes']} held-out batches "
            "(test stream), per seed (mse_T_after_1: batches 2..n):\n"
        )
        print(_md(agg))
        w = agg.pivot_table(index=["log_std_init", "seed"], columns="mode", values="mse_T")
        w["ratio agent/informer"] = w["agent_alone"] / w["informer_alone"]
        print("\nRatio of MSE of T, agent alone / informer alone:\n")
        print(_md(w.reset_index()))
        print("\nPaired per batch: batches where the agent's MSE of T is lower:\n")
        print(_md(_paired(cmp_, ["log_std_init"])))
        pre_file = folder / "compare_pretrained.csv"
        if pre_file.is_file():
            pre = pd.read_csv(pre_file)
            pg = pre.groupby(["seed", "mode"]).agg(
                mse_T=("mse_T", "mean"),
                mse_T_after_1=("mse_T", lambda x: float(x.iloc[1:].mean())),
                imitation_mean=("imitation_mean", "mean"),
                CB_final=("CB_final", "mean"),
                econ_cost=("econ_cost", "mean"),
                violations=("violations", "sum"),
                fallbacks=("fallbacks", "sum"),
            )
            print(
                "\nBC-pretrained agent (before any online episode) alone vs informer alone, "
                "same held-out batches (`pretrained` sub-command):\n"
            )
            print(_md(pg.reset_index()))
            print("\nPaired per batch (same realizations): batches where the agent is better:\n")
            print(_md(_paired(pre, [])))
        base_file = folder / "baseline_evaluation.csv"
        if base_file.is_file():
            bmeta = json.loads((folder / "baseline_meta.json").read_text())
            be = pd.read_csv(base_file)
            end = be[be["train_episode"] == be["train_episode"].max()]
            print(
                f"\nPlain PPO (stage 6, log_std_init {bmeta['log_std_init']}), evaluation "
                f"after K episodes; training fallbacks {bmeta['fallbacks_total']}:\n"
            )
            cols = ["method", "seed", "mode", "mse_T", "CB_final", "econ_cost", "fallbacks_sum"]
            print(_md(end[cols]))
            bc = pd.read_csv(folder / "baseline_comparison.csv")
            bc = bc[(bc["metric"] == "mse_T")]
            print("\nPlain PPO and informer alone, training-time MSE of T windows:\n")
            print(_md(bc[["method", "window", "mean", "min", "max", "n_seeds"]]))


def main() -> None:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="compute one scenario")
    r.add_argument("--kinetics-scale", type=float, default=1.0)
    r.add_argument("--log-stds", type=float, nargs="+", default=[-3.0, -2.0, -1.0, 0.0])
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    r.add_argument("--compare-episodes", type=int, default=20)
    r.add_argument("--override", action="append", default=[], help="extra section.field=value")
    r.add_argument("--config", default=str(ROOT / "configs" / "paper.yaml"))
    r.add_argument("--out", default=str(DATA))
    for name, text in (
        ("pretrained", "BC-pretrained agent alone vs informer alone"),
        ("baseline", "plain PPO (stage 6) with evaluation"),
    ):
        q = sub.add_parser(name, help=text)
        q.add_argument("--kinetics-scale", type=float, default=1.0)
        q.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
        q.add_argument("--compare-episodes", type=int, default=20)
        q.add_argument("--log-std", type=float, default=-3.0)
        q.add_argument("--override", action="append", default=[])
        q.add_argument("--config", default=str(ROOT / "configs" / "paper.yaml"))
        q.add_argument("--out", default=str(DATA))
    rep = sub.add_parser("report", help="print the markdown tables")
    rep.add_argument("--out", default=str(DATA))
    args = p.parse_args()
    {"run": run, "pretrained": pretrained, "baseline": baseline, "report": report}[args.cmd](args)


if __name__ == "__main__":
    main()
