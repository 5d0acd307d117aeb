"""The stage registry: which stages exist, in which order, and what a run will do.

Every flow (pipeline, exploration, sweep), the report and the CLI take their stage lists
from here, so nothing else names a stage. Each name is a module ``tasks/<name>.py`` that
defines ``SPEC`` (a :class:`tasks._stage.StageSpec`) and ``run`` (its Prefect task).

Nothing here runs a stage: keys follow from the config alone, the plan from the flags,
and :func:`preview` looks each key up in the store and estimates the time of the stages
that will compute.
"""

from __future__ import annotations

import importlib
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ilcirl_core.config import ExperimentConfig
from tasks._stage import StageSpec, estimate_seconds, stage_key
from tasks.settings import get_settings
from tasks.store import ArtifactStore

#: the main pipeline, in run order
PIPELINE: tuple[str, ...] = (
    "rto",
    "ltv",
    "ilc_study",
    "pretrain",
    "online",
    "baseline",
    "compare",
)
#: the exploration study (``ilcirl explore``): stage 5 per post-pretraining log-std
EXPLORATION: tuple[str, ...] = ("rto", "ltv", "pretrain", "exploration")
#: every stage of either, each once
STAGES: tuple[str, ...] = tuple(dict.fromkeys([*PIPELINE, *EXPLORATION]))

Action = Literal["run", "refresh", "skip"]


class PipelineError(RuntimeError):
    """The pipeline cannot run as asked (unknown stage, missing upstream artifact...)."""


@dataclass(frozen=True)
class Stage:
    """One stage: its spec and its Prefect task."""

    spec: StageSpec
    task: Any


def load_stages(names: Sequence[str] = PIPELINE) -> list[Stage]:
    """Import ``tasks/<name>.py`` for each name and check the wiring.

    Raises
    ------
    PipelineError
        If a module lacks ``SPEC``/``run``, its spec has another name, or a stage's
        upstream does not come earlier in ``names``.
    """
    from tasks._prefect import LazyTask

    stages: list[Stage] = []
    seen: set[str] = set()
    for name in names:
        module = importlib.import_module(f"tasks.{name}")
        spec, task = getattr(module, "SPEC", None), getattr(module, "run", None)
        if not isinstance(spec, StageSpec) or not isinstance(task, LazyTask):
            raise PipelineError(f"tasks/{name}.py must define SPEC (a StageSpec) and a task `run`")
        if spec.name != name:
            raise PipelineError(f"tasks/{name}.py defines SPEC.name={spec.name!r}")
        late = [u for u in spec.upstream if u not in seen]
        if late:
            raise PipelineError(f"stage {name} needs {late}, which must come earlier in the list")
        seen.add(name)
        stages.append(Stage(spec, task))
    return stages


def stage_keys(stages: Sequence[Stage], cfg: ExperimentConfig) -> dict[str, str]:
    """Every stage's key for ``cfg``: keys follow from the config alone, nothing runs."""
    keys: dict[str, str] = {}
    for st in stages:
        keys[st.spec.name] = stage_key(st.spec, cfg, {u: keys[u] for u in st.spec.upstream})
    return keys


def critical_path_seconds(
    stages: Sequence[Stage],
    cfg: ExperimentConfig,
    store: ArtifactStore,
    among: Collection[str] | None = None,
) -> dict[str, float]:
    """Each stage's estimated critical path: its cost model's estimate plus the longest chain
    of stages after it (those of ``among``, default all). Whoever runs stages side by side
    starts the longest first when several wait for a free process."""
    from tasks._pool import critical_paths

    names = [st.spec.name for st in stages if among is None or st.spec.name in among]
    seconds = {st.spec.name: estimate_seconds(st.spec, cfg, store)[0] for st in stages}
    return critical_paths(names, upstream_map(stages), seconds)


def upstream_map(stages: Sequence[Stage]) -> dict[str, tuple[str, ...]]:
    """Each stage's name and the names of the stages whose artifacts it reads."""
    return {st.spec.name: tuple(st.spec.upstream) for st in stages}


def downstream_of(name: str, upstream: Mapping[str, Sequence[str]]) -> set[str]:
    """``name`` and every stage that reads its artifacts, directly or through others."""
    found = {name}
    grew = True
    while grew:
        more = {s for s, ups in upstream.items() if found.intersection(ups)} - found
        found |= more
        grew = bool(more)
    return found


def plan(
    names: Sequence[str],
    only: str | None = None,
    refresh: str | None = None,
    until: str | None = None,
    *,
    upstream: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Action]:
    """What each stage does: ``run`` (cache allowed), ``refresh`` (recompute) or ``skip``.

    ``only`` runs that one stage (the others are looked up, never computed); ``refresh``
    recomputes that stage and every stage that depends on it (:func:`downstream_of` over
    ``upstream``, each stage's upstream stages; without it, every stage listed after it);
    ``until`` stops after that stage in the order of ``names`` (the later ones are skipped).

    Raises
    ------
    PipelineError
        If ``only``, ``refresh`` or ``until`` is not a stage name, if ``only`` comes after
        ``until`` (nothing would run), or if no stage that runs is one ``refresh`` would
        recompute.
    """
    names = list(names)
    for flag, value in (("--only", only), ("--refresh", refresh), ("--until", until)):
        if value is not None and value not in names:
            raise PipelineError(f"{flag} {value!r} is not a stage; stages are {names}")
    if refresh is None:
        recomputed: set[str] = set()
    elif upstream is None:
        recomputed = set(names[names.index(refresh) :])
    else:
        recomputed = downstream_of(refresh, upstream)
    last = names.index(until) if until is not None else len(names) - 1
    if only is not None and names.index(only) > last:
        raise PipelineError(
            f"--only {only!r} with --until {until!r}: {only} comes after {until}, so no "
            "stage would run; give one of them"
        )
    actions: dict[str, Action] = {}
    for i, name in enumerate(names):
        if (only is not None and name != only) or i > last:
            actions[name] = "skip"
        else:
            actions[name] = "refresh" if name in recomputed else "run"
    if refresh is not None and "refresh" not in actions.values():
        limit = f"--only {only!r}" if only is not None else f"--until {until!r}"
        raise PipelineError(
            f"--refresh {refresh!r} with {limit}: neither {refresh} nor a stage that depends "
            "on it would run, so nothing would be recomputed"
        )
    return actions


def missing_upstream_error(stage: str, missing: Sequence[str]) -> PipelineError:
    """The error of a stage asked to compute while upstream artifacts are not stored."""
    return PipelineError(
        f"stage {stage} needs the artifacts of {list(missing)}, which are not in the "
        "store for this config; run the pipeline without --only first"
    )


def check_upstream_stored(
    stages: Sequence[Stage], rows: Sequence[PlanRow], store: ArtifactStore
) -> None:
    """Refuse a plan (before anything starts) in which a stage computes while one of its
    upstream stages is skipped and not in the store.

    Raises
    ------
    PipelineError
        Naming the stage and the upstream artifacts it lacks.
    """
    by_name = {r.name: r for r in rows}
    for st in stages:
        row = by_name[st.spec.name]
        if not row.computes:
            continue
        missing = [
            u
            for u in st.spec.upstream
            if (up := by_name.get(u)) is not None
            and up.outcome == "skip"
            and store.lookup(u, up.key).status != "hit"
        ]
        if missing:
            raise missing_upstream_error(st.spec.name, missing)


@dataclass(frozen=True)
class PlanRow:
    """What one stage will do in a run, known before anything starts.

    Attributes
    ----------
    name, key
        The stage and its artifact key for the config.
    action
        The plan's action (``run``, ``refresh``, ``skip``).
    outcome
        ``store`` (a verified artifact will be read), ``compute`` (missing), ``recompute``
        (corrupt, or refresh asked for), ``skip``.
    seconds
        Estimated compute time (0 unless the stage computes).
    basis
        Where the estimate comes from (the stage's default cost or earlier artifacts).
    """

    name: str
    key: str
    action: Action
    outcome: str
    seconds: float
    basis: str

    @property
    def computes(self) -> bool:
        """Whether the stage computes in the run (missing, corrupt or refreshed)."""
        return self.outcome in ("compute", "recompute")


def preview(
    stages: Sequence[Stage],
    cfg: ExperimentConfig,
    actions: dict[str, Action],
    store: ArtifactStore,
) -> list[PlanRow]:
    """The plan of a run stage by stage: store hit or computation, and its estimated time."""
    keys = stage_keys(stages, cfg)
    rows = []
    for st in stages:
        name, action = st.spec.name, actions[st.spec.name]
        outcome, seconds, basis = "skip", 0.0, ""
        if action != "skip":
            status = "missing" if action == "refresh" else store.lookup(name, keys[name]).status
            outcome = {"hit": "store", "missing": "compute", "corrupt": "recompute"}[status]
            if action == "refresh":
                outcome = "recompute"
            if outcome != "store":
                seconds, basis = estimate_seconds(st.spec, cfg, store)
        rows.append(PlanRow(name, keys[name], action, outcome, seconds, basis))
    return rows


def format_duration(seconds: float) -> str:
    """``≈ 40 s``, ``≈ 12 min``, ``≈ 3.2 h``: the rough size of an estimate."""
    if seconds < 90:
        return f"≈ {seconds:.0f} s"
    if seconds < 5400:
        return f"≈ {seconds / 60:.0f} min"
    return f"≈ {seconds / 3600:.1f} h"


def resolve_config_path(config_path: str | Path) -> Path:
    """``config_path`` as given if it exists, else relative to the repository root."""
    p = Path(config_path).expanduser()
    if not p.is_absolute() and not p.exists():
        candidate = get_settings().repo_root / p
        if candidate.exists():
            return candidate.resolve()
    return p.resolve()
