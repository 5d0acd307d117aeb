"""The generic stage machinery every ``tasks/<stage>.py`` builds on.

A stage is described by a :class:`StageSpec`: its name, an explicit code version, the
config fields it reads, its upstream stages, the pure ``ilcirl_core`` function that
computes it, and optional hooks for its figures, its report section and its cost model.
:func:`tasks._run.run_stage` does everything else, the same way for every stage (key,
lock, store lookup, compute, commit, MLflow child run).

A stage module only declares its spec and its Prefect task (:mod:`tasks._prefect`)::

    SPEC = StageSpec(name="rto", version=1, reads=STAGE_READS["rto"], compute=...)
    run = stage_task(SPEC)

Nothing here imports Prefect: a stage runs the same from a notebook, a test or the CLI.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import Progress, StageOutput, Tables
from tasks.settings import get_settings
from tasks.store import ArtifactStore, Manifest, compute_key
from tasks.store_url import open_store

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

    from tasks.objstore import ObjectStore
    from tasks.tracking import Tracker

Source = Literal["computed", "recomputed", "store"]

_CONFIG_FIELDS = frozenset(ExperimentConfig.model_fields)
log = logging.getLogger(__name__)


def _frozen(mapping: Mapping[str, Mapping[str, object]]) -> Mapping[str, Mapping[str, object]]:
    return MappingProxyType({k: MappingProxyType(dict(v)) for k, v in mapping.items()})


@dataclass(frozen=True)
class Upstream:
    """What a stage receives from the stages it depends on (read-only).

    Attributes
    ----------
    tables
        ``tables["rto"]["trajectory"]``: each upstream stage's tables by name.
    blobs
        ``blobs["pretrain"]["agent.zip"]``: each upstream stage's binary outputs
        (checksum-verified).
    """

    tables: Mapping[str, Tables] = field(default_factory=dict)
    blobs: Mapping[str, Mapping[str, bytes]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tables", _frozen(self.tables))
        object.__setattr__(self, "blobs", _frozen(self.blobs))


#: ``compute(cfg, upstream, progress) -> StageOutput``: the pure core call
Compute = Callable[[ExperimentConfig, Upstream, Progress], StageOutput]
#: ``figures(output, cfg, upstream) -> {name: Figure}``, rendered to PNG when computed
Figures = Callable[[StageOutput, ExperimentConfig, Upstream], Mapping[str, "Figure"]]
#: ``report(tables) -> [(title, table)]``: what a reader of the run report wants to see
Report = Callable[[Mapping[str, "pd.DataFrame"]], Sequence[tuple[str, "pd.DataFrame"]]]
#: ``work(cfg) -> units``: the size of the computation, for the time estimate
Work = Callable[[ExperimentConfig], float]
#: ``track(tracker, run_id, manifest, cfg, upstream)``: more MLflow logging of a stage's
#: child run (e.g. the deployable controller as a registered model), before it is closed
Track = Callable[["Tracker", str, Manifest, ExperimentConfig, Mapping[str, Manifest]], None]
#: ``progress(done, total)``: one more observer of a stage's progress (e.g. Prefect's)
ProgressHook = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class StageSpec:
    """Everything the pipeline needs to know about one stage (keyword-only fields).

    Attributes
    ----------
    name
        Stage name, also its artifact folder and its module ``tasks/<name>.py``.
    version
        Explicit code version, part of the key. Bump it whenever a change to the stage's
        code (here or in ``ilcirl_core``) changes its outputs.
    reads
        Top-level config fields the stage reads. Only these key the artifact: changing any
        other field does not recompute the stage.
    upstream
        Names of the stages whose artifacts it consumes; their keys enter its key.
    compute
        ``compute(cfg, upstream, progress) -> StageOutput``, the pure core call; ``upstream``
        is an :class:`Upstream`.
    figures
        Optional ``figures(output, cfg, upstream) -> {name: Figure}``; stored as PNG with
        the artifact.
    report
        Optional ``report(tables) -> [(title, DataFrame)]``: the stage's section of the run
        report.
    work
        Optional ``work(cfg) -> units``: how much the stage computes for ``cfg`` (e.g.
        simulated plant steps).
    seconds_per_unit
        The cost of one work unit when no earlier artifact of the stage says better; None
        (the default): the stage's entry in :data:`COSTS_FILE` (:func:`default_costs`).
    description
        One line for ``ilcirl status`` and the docs.
    mlflow_tables
        Tables also logged with ``MlflowClient.log_table`` (rendered in MLflow's UI).
    track
        Optional ``track(tracker, run_id, manifest, cfg, upstream)``: more MLflow logging
        of the stage's child run; a failure is logged as a warning, not raised.
    """

    name: str
    version: int
    reads: tuple[str, ...]
    upstream: tuple[str, ...] = ()
    compute: Compute
    figures: Figures | None = None
    report: Report | None = None
    work: Work | None = None
    seconds_per_unit: float | None = None
    description: str = ""
    mlflow_tables: tuple[str, ...] = ()
    track: Track | None = None

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"stage name {self.name!r} must be a Python identifier")
        if not isinstance(self.version, int) or self.version < 1:
            raise ValueError(f"stage {self.name}: version={self.version!r} must be an int >= 1")
        unknown = [r for r in self.reads if r not in _CONFIG_FIELDS]
        if unknown:
            raise ValueError(
                f"stage {self.name}: reads={unknown} are not ExperimentConfig fields "
                f"(allowed: {sorted(_CONFIG_FIELDS)})"
            )


def default_store() -> ArtifactStore | ObjectStore:
    """The artifact store of the current settings (``ILCIRL_STORE_URL``, else
    ``ILCIRL_ARTIFACT_ROOT``): a local folder or an object store."""
    return open_store(get_settings().store_url)


def stage_key(spec: StageSpec, cfg: ExperimentConfig, upstream_keys: Mapping[str, str]) -> str:
    """Key of ``spec``'s artifact for ``cfg`` given its upstream artifact keys.

    Raises
    ------
    ValueError
        If ``upstream_keys`` does not name exactly the spec's upstream stages.
    """
    if set(upstream_keys) != set(spec.upstream):
        raise ValueError(
            f"stage {spec.name} needs upstream keys for {sorted(spec.upstream)}, "
            f"got {sorted(upstream_keys)}"
        )
    return compute_key(spec.name, spec.version, cfg.section(*spec.reads), upstream_keys)


def upstream_keys(spec: StageSpec, upstream: Mapping[str, Manifest] | None) -> dict[str, str]:
    """``{name: key}`` of the upstream manifests, checked against the spec.

    Raises
    ------
    ValueError
        If an upstream manifest is missing or belongs to another stage.
    """
    upstream = upstream or {}
    missing = [u for u in spec.upstream if upstream.get(u) is None]
    if missing:
        raise ValueError(
            f"stage {spec.name} needs the manifests of {missing} (got {sorted(upstream)})"
        )
    out = {}
    for u in spec.upstream:
        if upstream[u].get("stage") != u:
            raise ValueError(
                f"stage {spec.name}: upstream {u!r} got a manifest of stage "
                f"{upstream[u].get('stage')!r}"
            )
        out[u] = upstream[u]["key"]
    return out


def load_tables(manifest: Manifest, store: ArtifactStore | ObjectStore | None = None) -> Tables:
    """A stage's tables from its manifest, each file verified against the manifest.

    Parameters
    ----------
    manifest
        A manifest returned by a stage task (or read from ``manifest.json``).
    store
        The store holding it; default :func:`default_store`.
    """
    return (store or default_store()).load_tables(manifest)


def load_upstream(
    spec: StageSpec, upstream: Mapping[str, Manifest], store: ArtifactStore | ObjectStore
) -> Upstream:
    """The tables and blobs of ``spec``'s upstream stages, verified against their manifests."""
    return Upstream(
        tables={u: store.load_tables(upstream[u]) for u in spec.upstream},
        blobs={
            u: {name: store.load_blob(upstream[u], name) for name in upstream[u]["blobs"]}
            for u in spec.upstream
        },
    )


#: the default cost per work unit of each stage, measured by ``benchmarks/stage_costs.py``
COSTS_FILE = Path(__file__).with_name("stage_costs.json")


#: earlier artifacts count for an estimate when their work is within this factor of it
SIMILAR_WORK = 4.0


@functools.cache
def default_costs() -> dict[str, float]:
    """Seconds per work unit of each stage on the machine :data:`COSTS_FILE` names: the
    estimate of a stage that has no earlier artifact in the store. An unreadable file or
    entry only loses estimates (a warning says so), never a run."""
    try:
        raw = json.loads(COSTS_FILE.read_text())["seconds_per_unit"]
        items = raw.items()
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        log.warning("no default stage costs: %s is unreadable (%s)", COSTS_FILE, err)
        return {}
    costs = {}
    for name, value in items:
        if isinstance(value, int | float) and math.isfinite(value) and value >= 0:
            costs[str(name)] = float(value)
        else:
            log.warning("no default cost for stage %s: %r in %s", name, value, COSTS_FILE)
    return costs


def estimate_seconds(
    spec: StageSpec, cfg: ExperimentConfig, store: ArtifactStore | ObjectStore
) -> tuple[float, str]:
    """Estimated compute time of ``spec`` for ``cfg`` and what the estimate rests on.

    ``work(cfg)`` units times a cost per unit: the median of ``compute_seconds /
    work_units`` over the stage's earlier artifacts in ``store`` whose work was within
    :data:`SIMILAR_WORK` times this one's (a stage's fixed costs weigh more in a small
    run, so a quick run's cost per unit overstates a paper-scale one), else the spec's
    ``seconds_per_unit`` (by default its :func:`default_costs`).
    """
    if spec.work is None:
        return 0.0, "no cost model"
    units = float(spec.work(cfg))
    rates = [
        m["compute_seconds"] / m["work_units"]
        for m in store.history(spec.name)
        if isinstance(m.get("compute_seconds"), int | float)
        and isinstance(m.get("work_units"), int | float)
        and m["work_units"] > 0
        and units / SIMILAR_WORK <= m["work_units"] <= units * SIMILAR_WORK
    ]
    if rates:
        n = len(rates)
        return units * statistics.median(rates), f"measured on {n} earlier artifact(s) like it"
    rate = spec.seconds_per_unit
    if rate is None:
        rate = default_costs().get(spec.name)
    if rate is None:
        return 0.0, "no cost per unit known"
    return units * rate, "default cost per unit"
