"""Regenerate the numbers of docs/results.md for stages 1-3 on a config (paper by default).

Run: ``.venv/bin/python docs/make_core_results.py [configs/paper.yaml] > /tmp/core.md``
It prints Markdown: the RTO result, the LTV prediction errors and the ILC convergence table.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ilcirl_core import stages
from ilcirl_core.config import load_config


def main() -> None:
    path = (
        sys.argv[1]
        if len(sys.argv) > 1
        else Path(__file__).resolve().parents[1] / "configs" / "paper.yaml"
    )
    cfg = load_config(path, sys.argv[2:])
    t0 = time.perf_counter()
    rto = stages.run_rto(cfg)
    t_rto = time.perf_counter() - t0
    s = rto.summary
    print(f"### RTO (Eq. 56), config `{cfg.name}`\n")
    print(
        "| status | C_B(T_f) mol/L | objective | T max K | mean F L/s | IPOPT iterations | "
        "IPOPT solve s | stage wall s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print(
        f"| {s['status']} | {s['CB_final']:.4f} | {s['objective']:.4f} | {s['T_max']:.2f} | "
        f"{s['F_mean']:.3f} | {int(s['iterations'])} | {s['solve_time_s']:.2f} | "
        f"{t_rto:.2f} |\n"
    )
    ltv = stages.run_ltv(cfg, rto.tables)
    print(
        f"### LTV prediction of the plant's one-batch response "
        f"({cfg.ltv.validation_batches} batches, σ_u = {cfg.ltv.sigma_u} L/s, "
        f"σ_d = {cfg.ltv.sigma_d} K)\n"
    )
    print("| state | relative error | max abs error | RMS response |")
    print("|---|---|---|---|")
    for _, r in ltv.tables["validation"].iterrows():
        print(
            f"| {r['state']} | {r['rel_error']:.4f} | {r['max_abs_error']:.3g} | "
            f"{r['rms_response']:.3g} |"
        )
    t0 = time.perf_counter()
    ilc = stages.run_ilc_study(cfg, rto.tables, ltv.tables)
    t_ilc = time.perf_counter() - t0
    print(
        f"\n### ILC convergence study ({cfg.ilc.batches} batches, {t_ilc:.1f} s for all "
        "controllers)\n"
    )
    cols = [
        "mse_T",
        "CB_final",
        "cost",
        "du_rms",
        "T_violations",
        "fallbacks",
        "est_rmse_T",
        "est_err_CB_final",
    ]
    print("| controller | batch | " + " | ".join(cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for _, r in ilc.tables["summary"].iterrows():
        vals = " | ".join("–" if r.get(c) != r.get(c) else f"{r[c]:.4g}" for c in cols)
        print(f"| {r['mode']} | {int(r['batch'])} | {vals} |")


if __name__ == "__main__":
    main()
