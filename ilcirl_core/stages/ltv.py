"""Stage 2, ``ltv``: linearization and lifting along the nominal trajectory (Eqs. 1-6)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.config.sections import per_component
from ilcirl_core.ltv import LTVModel, build_ltv_model, ltv_model_from_matrices, validate_ltv
from ilcirl_core.plant import BatchPlant
from ilcirl_core.simulate import Simulator
from ilcirl_core.stages._common import (
    StageOutput,
    Tables,
    make_simulator,
    model_plant,
    true_plant,
)
from ilcirl_core.stages.reads import STAGE_READS
from ilcirl_core.stages.rto import nominal_from_tables

#: top-level config fields the stage reads (and whose values key its artifact)
READS: tuple[str, ...] = STAGE_READS["ltv"]


def run_ltv(cfg: ExperimentConfig, rto: Tables) -> StageOutput:
    """Stage 2: linearize and lift along the nominal trajectory; validate on the plant."""
    plant = model_plant(cfg)
    sim = make_simulator(cfg, plant)
    x_nom, u_nom = nominal_from_tables(plant, rto)
    model = build_ltv_model(sim, x_nom, u_nom)
    rng = np.random.default_rng([cfg.ltv.validation_seed, 2])  # shared by every study seed
    val = validate_ltv(
        model,
        sim,
        rng,
        batches=cfg.ltv.validation_batches,
        sigma_u=per_component(cfg.ltv.sigma_u),  # one value, or one per input
        sigma_d=per_component(cfg.ltv.sigma_d),  # one value, or one per disturbance input
    )
    vtab = pd.DataFrame(
        {
            "state": list(plant.state_names),
            "rel_error": val.rel_error,
            "max_abs_error": val.max_abs_error,
            "rms_response": val.rms_response,
        }
    )
    metrics = {
        f"rel_error_{n}": float(e) for n, e in zip(plant.state_names, val.rel_error, strict=True)
    }
    metrics["rel_error_max"] = float(val.rel_error.max())
    return StageOutput(
        tables={
            "matrices": ltv_matrices_table(model),
            "lifted": lifted_table(model),
            "validation": vtab,
        },
        metrics=metrics,
        summary={"N": model.N, "nx": model.nx, **metrics},
    )


def _long(name: str, M: np.ndarray, t: int | None = None) -> pd.DataFrame:
    r, c = np.nonzero(M) if t is None else np.indices(M.shape).reshape(2, -1)
    return pd.DataFrame(
        {
            "matrix": name,
            "t": np.int32(-1 if t is None else t),
            "row": r.astype(np.int32),
            "col": c.astype(np.int32),
            "value": M[r, c].astype(float),
        }
    )


def ltv_matrices_table(model: LTVModel) -> pd.DataFrame:
    """Long table ``(matrix, t, row, col, value)`` of ``A(t), B_u(t), B_d(t)``, ``F``, ``C``."""
    parts = [
        _long(name, M[t], t)
        for name, M in (("A", model.A), ("B_u", model.B_u), ("B_d", model.B_d))
        for t in range(model.N)
    ]
    parts += [_long("F", model.F, 0), _long("C", model.C, 0)]
    return pd.concat(parts, ignore_index=True)


def lifted_table(model: LTVModel) -> pd.DataFrame:
    """Long table of the non-zeros of ``Φ, Ψ_u, Ψ_d, Ω, Γ`` (``t = -1``)."""
    return pd.concat(
        [_long(n, getattr(model, n)) for n in ("Phi", "Psi_u", "Psi_d", "Omega", "Gamma")],
        ignore_index=True,
    )


def ltv_from_tables(plant: BatchPlant, rto: Tables, ltv: Tables) -> LTVModel:
    """Rebuild the :class:`LTVModel` from the RTO and LTV stage tables."""
    x_nom, u_nom = nominal_from_tables(plant, rto)
    m = ltv["matrices"]
    N = len(u_nom)

    def stack(name: str, rows: int, cols: int) -> np.ndarray:
        sub = m[m["matrix"] == name]
        out = np.zeros((N, rows, cols))
        out[sub["t"].to_numpy(), sub["row"].to_numpy(), sub["col"].to_numpy()] = sub["value"]
        return out

    def single(name: str, rows: int) -> np.ndarray:
        sub = m[m["matrix"] == name]
        out = np.zeros((rows, plant.nx))
        out[sub["row"].to_numpy(), sub["col"].to_numpy()] = sub["value"]
        return out

    A = stack("A", plant.nx, plant.nx)
    B_u = stack("B_u", plant.nx, plant.nu)
    B_d = stack("B_d", plant.nx, plant.nd)
    F = single("F", len(plant.online_outputs))
    C = single("C", len(plant.quality_outputs))
    return ltv_model_from_matrices(A, B_u, B_d, F, C, x_nom, u_nom)


def context(
    cfg: ExperimentConfig, rto: Tables, ltv: Tables
) -> tuple[BatchPlant, LTVModel, Simulator]:
    """What the stages after ``ltv`` act with.

    Returns ``(model plant, LTV model, simulator of the true plant)``.
    """
    plant = model_plant(cfg)
    return plant, ltv_from_tables(plant, rto, ltv), make_simulator(cfg, true_plant(cfg))
