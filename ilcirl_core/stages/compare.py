"""Stage 7, ``compare``: IL-CIRL (stage 5) against plain PPO and the informer alone (stage 6).

A cheap stage on top of the two training stages, so that neither has to recompute the
other's episodes to build the comparison of Section 4.5 (Fig. 16).
"""

from __future__ import annotations

import pandas as pd

from ilcirl_core.metrics import COMPARISON_METRICS, window_stats
from ilcirl_core.stages._common import StageOutput, Tables
from ilcirl_core.stages.reads import STAGE_READS

#: top-level config fields the stage reads: none (its upstream keys say everything)
READS: tuple[str, ...] = STAGE_READS["compare"]
#: the order methods appear in tables
METHODS = ("ilcirl", "ppo", "informer")


def run_compare(online: Tables, baseline: Tables) -> StageOutput:
    """Merge the per-episode metrics of stages 5 and 6 and tabulate them.

    Parameters
    ----------
    online, baseline
        Tables of the ``online`` and ``baseline`` stages (each with ``episodes``, long by
        ``method, seed, episode``, and ``evaluation``).

    Returns
    -------
    StageOutput
        Tables ``episodes`` (all methods), ``comparison`` (window statistics: first
        episode, first 10, last 100; mean, std, min, max over seeds) and ``evaluation``
        (the deterministic evaluation episodes of both stages); metrics: the mean tracking
        error and violations per method and window.
    """
    episodes = pd.concat([online["episodes"], baseline["episodes"]], ignore_index=True)
    order = {m: i for i, m in enumerate(METHODS)}
    episodes = episodes.sort_values(
        ["method", "seed", "episode"], key=lambda c: c.map(order) if c.name == "method" else c
    ).reset_index(drop=True)
    comp = window_stats(episodes, ["method"], COMPARISON_METRICS)
    tables = {"episodes": episodes, "comparison": comp}
    evals = [t["evaluation"] for t in (online, baseline) if "evaluation" in t]
    if evals:
        tables["evaluation"] = pd.concat(evals, ignore_index=True)
    sel = comp[comp["metric"].isin(["mse_tracked", "violations"])]
    metrics = {
        f"{r['method']}/{r['metric']}_{r['window']}": float(r["mean"])
        for r in sel.to_dict("records")
    }
    return StageOutput(tables=tables, metrics=metrics, summary=dict(metrics))
