"""The Prefect artifacts of a stage run: its markdown summary, its links, and its progress.

Keys come from :func:`artifact_key` (lowercase letters, digits and dashes only, as Prefect
requires)."""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasks._stage import Source
from tasks.store import ArtifactStore, Manifest

if TYPE_CHECKING:
    from tasks.objstore import ObjectStore

log = logging.getLogger("ilcirl.prefect")

#: Prefect state name per source of a stage's result
STATE_NAMES: dict[Source, str] = {
    "computed": "Computed",
    "recomputed": "Recomputed",
    "store": "FromStore",
}


def artifact_key(*parts: str) -> str:
    """A Prefect artifact key from ``parts``: lowercase letters, digits and dashes only."""
    text = "-".join(parts).lower()
    return re.sub(r"-{2,}", "-", re.sub(r"[^a-z0-9]", "-", text)).strip("-")


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value).replace("|", "\\|")


def stage_markdown(manifest: Manifest, source: Source) -> str:
    """A stage's key numbers as a markdown table: the manifest's metrics and its tables."""
    stage, key = manifest["stage"], manifest["key"]
    lines = [
        f"# {stage}",
        "",
        f"`{key}` ({STATE_NAMES[source]}, generation `{manifest['generation']}`, "
        f"created {manifest['created_at']}, computed in {manifest.get('compute_seconds', '?')} s)",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    metrics = manifest.get("metrics", {})
    lines += [f"| {_cell(k)} | {_cell(v)} |" for k, v in sorted(metrics.items())]
    if not metrics:
        lines.append("| (none) | |")
    lines += ["", "| table | rows |", "|---|---|"]
    files = manifest.get("files", {})
    for t in manifest.get("tables", []):
        lines.append(f"| {_cell(t)} | {files.get(f'{t}.parquet', {}).get('rows', '?')} |")
    return "\n".join(lines) + "\n"


def in_a_prefect_run() -> bool:
    """Whether this code runs inside a Prefect flow or task run (artifacts attach to it).

    Outside one (a task's ``.fn`` called from a notebook or a test) an artifact belongs to
    no run, and creating it would make Prefect start a temporary server of its own.
    """
    from prefect.context import FlowRunContext, TaskRunContext

    return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def publish_stage_artifacts(
    config_name: str, manifest: Manifest, source: Source, store: ArtifactStore | ObjectStore
) -> list[str]:
    """Publish a stage's Prefect artifacts in the current task run; return their keys.

    A markdown artifact ``<config>-<stage>-summary`` (:func:`stage_markdown`) and a link
    artifact ``<config>-<stage>-folder`` to the artifact's generation folder (``file://``, or
    the object store's ``s3://`` URL).
    Outside a Prefect run (a task's ``.fn`` called from a notebook or a test) there is no
    run to attach them to, and nothing is published: creating one there would start a
    temporary Prefect server of its own. If the API refuses them, nothing fails: a warning
    is logged.
    """
    from prefect.artifacts import create_link_artifact, create_markdown_artifact

    if not in_a_prefect_run():
        return []

    stage = manifest["stage"]
    summary = artifact_key(config_name, stage, "summary")
    folder = artifact_key(config_name, stage, "folder")
    try:
        create_markdown_artifact(
            markdown=stage_markdown(manifest, source),
            key=summary,
            description=f"{stage}: key numbers of artifact {manifest['key'][:12]}",
        )
        where = store.location(manifest)
        create_link_artifact(
            link=where if "://" in where else Path(where).as_uri(),
            link_text=f"{stage} artifact folder ({manifest['key'][:12]})",
            key=folder,
            description=f"{stage}: tables, figures, blobs and manifest.json",
        )
    except Exception as err:  # the stage's result stands without its UI artifacts
        log.warning("%s: Prefect artifacts not published: %s: %s", stage, type(err).__name__, err)
        return []
    return [summary, folder]


def publish_report_link(config_name: str, page: Path) -> str | None:
    """Publish a link artifact ``<config>-report`` to a run's HTML report (``file://``)."""
    from prefect.artifacts import create_link_artifact

    key = artifact_key(config_name, "report")
    try:
        create_link_artifact(
            link=page.resolve().as_uri(),
            link_text=f"run report {page.name}",
            key=key,
            description="the run's HTML report (config, cache status, tables, figures)",
        )
    except Exception as err:
        log.warning("report link artifact not published: %s: %s", type(err).__name__, err)
        return None
    return key


class ProgressArtifact:
    """A ``progress(done, total)`` observer that mirrors a stage's progress in Prefect.

    The progress artifact is created at the first report (so a stage taken from the store
    creates none) and updated at most every ``interval_s`` seconds, and at the end; outside
    a Prefect run there is none (:func:`in_a_prefect_run`). Failures of the API are logged
    once and then ignored.
    """

    def __init__(self, key: str, label: str, interval_s: float = 2.0) -> None:
        self.key, self.label, self.interval_s = key, label, interval_s
        self.artifact_id: Any = None
        self.failed = not in_a_prefect_run()  # outside a run: nothing to attach it to
        self._last = -float("inf")
        self._percent = 0.0

    def __call__(self, done: int, total: int) -> None:
        if self.failed or total <= 0:
            return
        self._percent = min(100.0, 100.0 * done / total)
        now = time.monotonic()
        if self.artifact_id is not None and now - self._last < self.interval_s:
            return
        self._last = now
        self._send()

    def _send(self) -> None:
        from prefect.artifacts import create_progress_artifact, update_progress_artifact

        try:
            if self.artifact_id is None:
                self.artifact_id = create_progress_artifact(
                    progress=self._percent,
                    key=self.key,
                    description=f"{self.label}: progress of the computation",
                )
            else:
                update_progress_artifact(self.artifact_id, progress=self._percent)
        except Exception as err:
            self.failed = True
            log.warning("%s: progress artifact failed: %s: %s", self.label, type(err).__name__, err)

    def finish(self) -> None:
        """The last update (100 % if the computation reported its end)."""
        if self.artifact_id is not None and not self.failed:
            self._send()
