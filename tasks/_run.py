"""Running a stage: :func:`run_stage`, the same way for every stage.

1. derive the stage key from the spec, the config fields it reads and the upstream keys;
2. take the key's inter-process lock and look the key up in the artifact store (the
   manifest's own checksum and every file's checksum verified);
3. on a hit, return the stored manifest; on a miss (or a corrupt artifact, which is
   logged) load the upstream tables and blobs, call the core function (with a progress
   bar), render its figures and commit the artifact atomically;
4. log the stage as a child MLflow run of the pipeline's run (when a parent is given; while
   stages run side by side, in the stage pool's logging thread, so that the next stage
   does not wait for it);
5. return a :class:`StageRun` whose manifest is small JSON, never arrays.

Nothing here imports Prefect: a stage runs the same from a notebook, a test or the CLI.
"""

from __future__ import annotations

import functools
import io
import logging
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.parallel import blas_on_one_thread
from tasks._pool import bar_position, current_pool, release_bar_position
from tasks._stage import (
    ProgressHook,
    Source,
    StageSpec,
    default_store,
    load_upstream,
    stage_key,
    upstream_keys,
)
from tasks.store import ArtifactStore, Lookup, Manifest

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from tasks.objstore import ObjectStore
    from tasks.tracking import Tracker

_LIBRARIES = (
    "ilcirl",
    "numpy",
    "scipy",
    "casadi",
    "pandas",
    "pyarrow",
    "torch",
    "stable-baselines3",
)


def _logger() -> logging.Logger | logging.LoggerAdapter[logging.Logger]:
    """Prefect's run logger inside a task or flow run (shown in the UI), else ``ilcirl``."""
    if "prefect" not in sys.modules:  # no Prefect run without Prefect (and no import)
        return logging.getLogger("ilcirl.stage")
    from prefect.exceptions import MissingContextError
    from prefect.logging import get_run_logger

    try:
        return get_run_logger()
    except MissingContextError:
        return logging.getLogger("ilcirl.stage")


@dataclass(frozen=True)
class StageRun:
    """Outcome of :func:`run_stage`.

    Attributes
    ----------
    manifest
        The artifact's manifest (small JSON).
    source
        ``computed``, ``recomputed`` (the stored artifact was corrupt, or a refresh was
        asked for) or ``store`` (a verified artifact store hit).
    seconds
        Wall time of the call.
    """

    manifest: Manifest
    source: Source
    seconds: float

    @property
    def cache_hit(self) -> bool:
        """Whether the result came from the store rather than a computation."""
        return self.source == "store"


#: how a stage shows its progress (``ILCIRL_PROGRESS``): a tqdm bar, a log line every
#: :data:`LOG_EVERY_S` (for output kept in a file, where a bar's redrawn lines pile up; and
#: what a local sweep's workers do: two processes' bars on one terminal overwrite each
#: other's lines and the log's), or ``auto``: a bar on a terminal, log lines otherwise
PROGRESS_MODES = ("auto", "bar", "log")
LOG_EVERY_S = 10.0


def progress_mode() -> str:
    """``ILCIRL_PROGRESS`` (default ``auto``) resolved to ``bar`` or ``log``: ``auto`` is a
    bar when standard error (where tqdm draws) is a terminal.

    Raises
    ------
    ConfigError
        If it is set to anything but one of :data:`PROGRESS_MODES`.
    """
    import os
    import sys

    from ilcirl_core.config import ConfigError

    mode = os.environ.get("ILCIRL_PROGRESS", "").strip() or "auto"
    if mode not in PROGRESS_MODES:
        raise ConfigError(
            f"ILCIRL_PROGRESS={mode!r}: not a progress mode; the modes are {PROGRESS_MODES}"
        )
    if mode == "auto":
        tty = sys.stderr is not None and sys.stderr.isatty()
        return "bar" if tty else "log"
    return mode


class _Bar:
    """A ``progress(done, total)`` callback drawing a tqdm bar, created on first call, or
    (mode ``log``) logging ``tag: done/total`` at most every :data:`LOG_EVERY_S` seconds.

    ``hook`` (if given) is told every call too, bar or not.
    """

    def __init__(
        self,
        label: str,
        enabled: bool,
        hook: ProgressHook | None = None,
        position: int | None = None,
        tag: str | None = None,
        mode: str = "bar",
    ) -> None:
        self.label, self.enabled, self.bar, self.hook = label, enabled, None, hook
        self.position, self.tag, self.mode = position, tag or label, mode
        self._logged = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        if self.hook is not None:
            self.hook(done, total)
        if not self.enabled:
            return
        if self.mode == "log":
            now = time.monotonic()
            if now - self._logged >= LOG_EVERY_S and done < total:
                self._logged = now
                _logger().info("%s: %d/%d (%.0f %%)", self.tag, done, total, 100 * done / total)
            return
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total,
                desc=self.label,
                unit="it",
                mininterval=0.5,
                position=self.position,
                leave=True,
            )
        self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        release_bar_position(self.position)
        self.position = None


def _library_versions() -> dict[str, str]:
    out = {}
    for lib in _LIBRARIES:
        try:
            out[lib] = version(lib)
        except PackageNotFoundError:
            out[lib] = "absent"
    return out


def render_figures(figs: Mapping[str, Figure]) -> dict[str, bytes]:
    """Each figure as PNG bytes (the figures are closed)."""
    import matplotlib.pyplot as plt

    out = {}
    for name, fig in figs.items():
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        out[name] = buf.getvalue()
    return out


def run_stage(  # long: its numpydoc docstring
    spec: StageSpec,
    cfg: ExperimentConfig,
    upstream: Mapping[str, Manifest] | None = None,
    *,
    store: ArtifactStore | ObjectStore | None = None,
    refresh: bool = False,
    tracker: Tracker | None = None,
    parent_run_id: str | None = None,
    progress: bool = True,
    on_progress: ProgressHook | None = None,
    isolate: bool = False,
) -> StageRun:
    """Return ``spec``'s artifact for ``cfg``: from the store, or computed and stored.

    Parameters
    ----------
    spec
        The stage.
    cfg
        The experiment config (only ``spec.reads`` of it keys the artifact).
    upstream
        ``{upstream stage name: manifest}`` for every name in ``spec.upstream``.
    store
        Artifact store; default :func:`default_store`.
    refresh
        Recompute the artifact even if a valid one is stored (a new generation is
        committed; processes reading the old one keep it).
    tracker, parent_run_id
        With a parent run id, the stage is logged as a child run (``tracker`` defaults to
        a :class:`tasks.tracking.Tracker` of the current settings).
    progress
        Draw a progress bar if the core function reports progress.
    on_progress
        Also called with ``(done, total)`` whenever the core function reports progress
        (with or without the bar).
    isolate
        Compute in a process of the pipeline's stage pool, if the flow opened one
        (:mod:`tasks._pool`), so that another stage can compute beside it.

    Returns
    -------
    StageRun
        The manifest and where it came from.
    """
    t0 = time.perf_counter()
    log = _logger()
    store = store or default_store()
    up_keys = upstream_keys(spec, upstream)
    key = stage_key(spec, cfg, up_keys)
    tag = f"{spec.name} [{key[:12]}]"
    with store.lock(spec.name, key):
        found = Lookup("missing") if refresh else store.lookup(spec.name, key)
        if found.status == "hit" and found.manifest is not None:
            manifest, source = found.manifest, "store"
            log.info("%s: taken from the artifact store (%s)", tag, store.path(spec.name, key))
        else:
            source = _announce(log, tag, refresh, found)
            isolated = isolate and current_pool() is not None
            if isolated:
                log.info("%s: computing in a stage process", tag)
            mode = progress_mode()  # before a bar's line is claimed
            bar = _Bar(spec.name, progress, on_progress, bar_position(), tag, mode)
            manifest = _compute_and_store(
                spec, cfg, upstream or {}, store, key, up_keys, bar, isolated
            )
            log.info("%s: computed in %.1f s and stored", tag, manifest["compute_seconds"])
    if parent_run_id is not None:
        from tasks.tracking import Tracker

        up = dict(upstream or {})
        tracker = tracker or Tracker()
        track = spec.track
        log_it = functools.partial(
            tracker.log_stage,
            parent_run_id,
            manifest,
            source=source,
            store=store,
            config_hash=cfg.config_hash(),
            upstream=up,
            mlflow_tables=spec.mlflow_tables,
            extra=(lambda run_id: track(tracker, run_id, manifest, cfg, up)) if track else None,
        )
        pool = current_pool()
        if pool is not None:  # stages side by side: the logging must not hold up the next
            pool.defer(log_it, f"MLflow logging of {tag}")
        else:
            log_it()
    return StageRun(manifest=manifest, source=source, seconds=time.perf_counter() - t0)


def _announce(
    log: logging.Logger | logging.LoggerAdapter[logging.Logger],
    tag: str,
    refresh: bool,
    found: Lookup,
) -> Source:
    """Log why the stage computes; return the source it will report."""
    if refresh:
        log.info("%s: refresh requested, recomputing", tag)
        return "recomputed"
    if found.status == "corrupt":
        log.warning("%s: stored artifact is corrupt (%s); recomputing", tag, found.reason)
        return "recomputed"
    log.info("%s: not in store, computing", tag)
    return "computed"


def _compute_and_store(
    spec: StageSpec,
    cfg: ExperimentConfig,
    upstream: Mapping[str, Manifest],
    store: ArtifactStore | ObjectStore,
    key: str,
    up_keys: Mapping[str, str],
    bar: _Bar,
    isolate: bool,
) -> Manifest:
    up = load_upstream(spec, upstream, store)
    pool = current_pool() if isolate else None
    t0 = time.perf_counter()
    try:
        if pool is not None:
            output, figures, seconds = pool.compute(spec.name, cfg, up.tables, up.blobs, bar)
        else:
            with blas_on_one_thread():  # as in the stage processes: the same bits anywhere
                output = spec.compute(cfg, up, bar)
            seconds = time.perf_counter() - t0
    finally:
        bar.close()
    if pool is None:
        figures = render_figures(spec.figures(output, cfg, up)) if spec.figures else {}
    extra: dict[str, object] = {
        "compute_seconds": round(seconds, 3),
        "config_hash": cfg.config_hash(),
        "libraries": _library_versions(),
    }
    if spec.work is not None:
        extra["work_units"] = float(spec.work(cfg))
    return store.write(
        spec.name,
        key,
        output,
        version=spec.version,
        config=cfg.section(*spec.reads),
        upstream=up_keys,
        figures=figures,
        extra=extra,
    )
