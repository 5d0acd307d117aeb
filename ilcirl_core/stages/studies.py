"""Studies on top of the pipeline's stages: the exploration study and agent vs informer.

* :func:`run_exploration_study` (stage ``exploration``): stage 5 once per value of the
  policy's log-std after pretraining.
* :func:`compare_agent_vs_informer`: a trained agent alone against the informer alone on
  held-out batches no training or evaluation episode saw.
"""

from __future__ import annotations

from typing import Any

import pandas as pd

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.metrics import long_series
from ilcirl_core.rl import envs
from ilcirl_core.rl.agent_io import load_agent
from ilcirl_core.rl.evaluation import evaluate_modes
from ilcirl_core.rl.threads import single_thread
from ilcirl_core.stages._common import Progress, StageOutput, Tables
from ilcirl_core.stages.ltv import context
from ilcirl_core.stages.online import run_online
from ilcirl_core.stages.reads import STAGE_READS

#: top-level config fields the exploration stage reads
READS: tuple[str, ...] = STAGE_READS["exploration"]


def with_online(cfg: ExperimentConfig, **updates: Any) -> ExperimentConfig:
    """``cfg`` with ``online`` fields replaced, validated like a loaded config."""
    data = cfg.model_dump(mode="json")
    data["online"] = {**data["online"], **updates}
    return ExperimentConfig.model_validate(data)


#: per-seed columns of the exploration study (mode, metric, column of the evaluation table)
_STUDY_EVAL: tuple[tuple[str, str], ...] = (
    ("agent_alone", "mse_tracked"),
    ("agent_alone", "mse_tracked_last"),
    ("agent_alone", "product_final"),
    ("agent_alone", "econ_cost"),
    ("agent_alone", "violations_sum"),
    ("agent_alone", "fallbacks_sum"),
    ("fused", "mse_tracked"),
    ("informer_alone", "mse_tracked"),
    ("informer_alone", "mse_tracked_last"),
    ("informer_alone", "product_final"),
    ("informer_alone", "econ_cost"),
)


def _study_seed_rows(out: StageOutput, value: float) -> list[dict[str, Any]]:
    ev = out.tables["evaluation"]
    eps = out.tables["episodes"]
    rows: list[dict[str, Any]] = []
    for _, g in eps.groupby("seed", sort=True):
        g = g.sort_values("episode")
        s = int(g["seed"].iloc[0])
        row: dict[str, Any] = {"log_std_init": float(value), "seed": int(g["seed"].iloc[0])}
        row["train_mse_tracked_first_10"] = float(g.head(10)["mse_tracked"].mean())
        row["train_mse_tracked_last_100"] = float(g.tail(100)["mse_tracked"].mean())
        row["train_violations_sum"] = float(g["violations"].sum())
        row["train_fallbacks_sum"] = float(g["fallbacks"].sum())
        e = ev[ev["seed"] == s]
        end = e[e["train_episode"] == e["train_episode"].max()].set_index("mode")
        for mode, col in _STUDY_EVAL:
            row[f"eval_{mode}_{col}_end"] = float(end.loc[mode, col])
        row["eval_agent_alone_mse_tracked_best"] = float(
            e.loc[e["mode"] == "agent_alone", "mse_tracked"].min()
        )
        rows.append(row)
    return rows


def _study_table(per_seed: pd.DataFrame) -> pd.DataFrame:
    """Per log-std value: means over seeds, min/max of the main errors, the seed count."""
    value_cols = [c for c in per_seed.columns if c not in ("log_std_init", "seed")]
    g = per_seed.groupby("log_std_init", sort=False)
    study = g[value_cols].mean()
    for c in ("train_mse_tracked_last_100", "eval_agent_alone_mse_tracked_end"):
        study[f"{c}_min"] = g[c].min()
        study[f"{c}_max"] = g[c].max()
    study["n_seeds"] = g.size().astype("int64")
    return study.reset_index()


@single_thread
def run_exploration_study(  # long: its docstring; one loop over the grid
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    pretrain_blobs: dict[str, bytes],
    log_stds: list[float] | tuple[float, ...],
    progress: Progress | None = None,
    pretrain: Tables | None = None,
) -> StageOutput:
    """Stage 5 for a grid of post-pretraining log-stds, same seeds.

    Behaviour cloning fits the policy mean only, so the Gaussian's spread at the start of
    online training is a free choice (``online.log_std_init``, raw action units: the input's
    std is ``exp(log_std)·(u_ub − u_lb)/2``). While θ of Eq. 44 is large the informer masks the
    exploration noise; as ``(K − k)/K → 0`` the noisy agent takes over. For each value
    ``v`` this runs :func:`run_online` with ``online.log_std_init = v`` (everything else,
    seeds included, unchanged) and reports training-time and deterministic evaluation
    errors.

    Parameters
    ----------
    cfg, rto, ltv, pretrain_blobs, pretrain
        As for :func:`run_online`.
    log_stds
        Values of ``online.log_std_init``.
    progress
        Optional ``(done, total)`` over all values.

    Returns
    -------
    StageOutput
        Tables ``study`` (per value: means over seeds, and min/max over seeds of the main
        errors), ``study_seeds`` (per value and seed: training tracking MSE over the first 10
        and last 100 episodes (stochastic actions, as Fig. 16), violations and informer
        fallbacks during training; at the last evaluation point the agent-alone, fused and
        informer-alone tracking MSE, product, Eq.-57 cost, violations and fallbacks),
        ``episodes`` and ``evaluation`` of all runs with a ``log_std_init`` column; series
        ``study/log_std<v>/eval/<mode>/seed<s>/mse_tracked``; blobs
        ``agent_logstd<v>_seed<s>.zip``.
    """
    if not log_stds:
        raise ValueError("log_stds must not be empty")
    K, n_seeds = cfg.online.episodes, len(cfg.online.seeds)
    grand = K * n_seeds * len(log_stds)
    seed_rows: list[dict[str, Any]] = []
    eps_parts: list[pd.DataFrame] = []
    ev_parts: list[pd.DataFrame] = []
    series_parts: list[pd.DataFrame] = []
    blobs: dict[str, bytes] = {}
    for j, v in enumerate(log_stds):
        sub = with_online(cfg, log_std_init=float(v))
        offset = j * K * n_seeds

        def sub_progress(done: int, total: int, _off: int = offset) -> None:
            if progress is not None:
                progress(_off + done, grand)

        out = run_online(sub, rto, ltv, pretrain_blobs, progress=sub_progress, pretrain=pretrain)
        seed_rows += _study_seed_rows(out, float(v))
        for name in ("episodes", "evaluation"):
            t = out.tables[name].copy()
            t.insert(0, "log_std_init", float(v))
            (eps_parts if name == "episodes" else ev_parts).append(t)
        ev = out.tables["evaluation"]
        for (mode, s), g in ev.groupby(["mode", "seed"], sort=False):
            series_parts.append(
                long_series(
                    g, "train_episode", f"study/log_std{v:g}/eval/{mode}/seed{s}/", ["mse_tracked"]
                )
            )
        for s in cfg.online.seeds:
            blobs[f"agent_logstd{v:g}_seed{s}.zip"] = out.blobs[f"agent_seed{s}.zip"]
    per_seed = pd.DataFrame(seed_rows)
    study = _study_table(per_seed)
    metrics = {
        f"log_std{r['log_std_init']:g}_{c}": float(r[c])
        for _, r in study.iterrows()
        for c in (
            "train_mse_tracked_last_100",
            "eval_agent_alone_mse_tracked_end",
            "train_fallbacks_sum",
        )
    }
    return StageOutput(
        tables={
            "study": study,
            "study_seeds": per_seed,
            "episodes": pd.concat(eps_parts, ignore_index=True),
            "evaluation": pd.concat(ev_parts, ignore_index=True),
        },
        metrics=metrics,
        series=pd.concat(series_parts, ignore_index=True),
        blobs=blobs,
        summary={"log_stds": [float(v) for v in log_stds], **metrics},
    )


@single_thread
def compare_agent_vs_informer(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    agent_blob: bytes,
    episodes: int,
    seeds: list[int] | tuple[int, ...],
    stream: int = envs.ONLINE_TEST_STREAM,
) -> pd.DataFrame:
    """The trained agent alone against the informer alone, same realizations.

    For each seed, ``episodes`` consecutive batches of the true plant
    (``disturbance.plant_overrides`` sets the model mismatch) on held-out realizations
    ``default_rng([seed, stream])`` (by default :data:`envs.ONLINE_TEST_STREAM`, used by
    neither training nor the training-time evaluation): the agent deterministic with θ = 0
    (the informer only filters, Eq. 45's estimate is the observation) and the informer alone
    with θ = 1, each a fresh deployment (:func:`evaluate_modes`).

    Returns
    -------
    pandas.DataFrame
        One row per (seed, mode, eval_episode) with the evaluation metrics (tracking error,
        product, Eq.-57 cost, bound violations, informer fallbacks, ...).
    """
    plant, model, sim = context(cfg, rto, ltv)
    agent = load_agent(agent_blob)
    rows: list[dict[str, Any]] = []
    for s in seeds:
        for r in evaluate_modes(
            cfg,
            plant,
            model,
            sim,
            agent,
            seed=int(s),
            episodes=episodes,
            modes=("agent_alone", "informer_alone"),
            k=cfg.online.episodes,
            stream=stream,
        ):
            rows.append({"seed": int(s), **r})
    df = pd.DataFrame(rows)
    df["seed"] = df["seed"].astype("int64")
    return df
