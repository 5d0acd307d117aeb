"""Pure stage functions: config + upstream tables in, a :class:`StageOutput` out.

Each stage of the pipeline is one module here, its ``READS`` (the top-level config fields
it reads, which key its artifact) beside its function. No files, no Prefect, no MLflow: the
``tasks/`` layer writes the tables as Parquet and logs the metrics.

==============  ==========================================  ================================
stage           function                                    module
==============  ==========================================  ================================
``rto``         :func:`run_rto` (Eq. 56)                    :mod:`.rto`
``ltv``         :func:`run_ltv` (Eqs. 1-6)                  :mod:`.ltv`
``ilc_study``   :func:`run_ilc_study` (Section 4.2)         :mod:`.ilc_study`
``pretrain``    :func:`run_pretrain` (Algorithm 1, BC)      :mod:`.pretrain`
``online``      :func:`run_online` (Algorithm 2)            :mod:`.online`
``baseline``    :func:`run_baseline` (Section 4.5)          :mod:`.online`
``compare``     :func:`run_compare` (Fig. 16)               :mod:`.compare`
``exploration`` :func:`run_exploration_study`               :mod:`.studies`
==============  ==========================================  ================================
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

from ilcirl_core.stages._common import (
    Progress,
    StageOutput,
    Tables,
    check_plant,
    make_simulator,
    model_plant,
    reactor_unit_defaults,
    true_plant,
)
from ilcirl_core.stages.reads import STAGE_READS

#: the stage functions, imported on first use: they import torch, SB3 and CasADi, which
#: keying, planning and reading a stage never need
_LAZY: dict[str, str] = {
    "run_rto": "rto",
    "nominal_from_tables": "rto",
    "run_ltv": "ltv",
    "context": "ltv",
    "ltv_from_tables": "ltv",
    "run_ilc_study": "ilc_study",
    "run_pretrain": "pretrain",
    "run_online": "online",
    "run_baseline": "online",
    "run_compare": "compare",
    "run_exploration_study": "studies",
    "compare_agent_vs_informer": "studies",
}

if TYPE_CHECKING:
    from ilcirl_core.stages.compare import run_compare
    from ilcirl_core.stages.ilc_study import run_ilc_study
    from ilcirl_core.stages.ltv import context, ltv_from_tables, run_ltv
    from ilcirl_core.stages.online import run_baseline, run_online
    from ilcirl_core.stages.pretrain import run_pretrain
    from ilcirl_core.stages.rto import nominal_from_tables, run_rto
    from ilcirl_core.stages.studies import compare_agent_vs_informer, run_exploration_study


def __getattr__(name: str) -> Any:
    """The stage functions of :data:`_LAZY`, imported when first asked for."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


__all__ = [
    "STAGE_READS",
    "Progress",
    "StageOutput",
    "Tables",
    "check_plant",
    "compare_agent_vs_informer",
    "context",
    "ltv_from_tables",
    "make_simulator",
    "model_plant",
    "nominal_from_tables",
    "reactor_unit_defaults",
    "run_baseline",
    "run_compare",
    "run_exploration_study",
    "run_ilc_study",
    "run_ltv",
    "run_online",
    "run_pretrain",
    "run_rto",
    "true_plant",
]
