"""The run report: one self-contained HTML page per pipeline run, from stored artifacts only.

``build_report`` never computes a stage: it resolves each stage's artifact key (from the
MLflow run's child runs, or from a config), reads the verified tables and figures from the
artifact store, and writes ``data/reports/<name>.html`` with the figures embedded. What a
stage shows is its own business: the ``report`` hook of its spec picks the tables. Each
stage links to its MLflow run page (machine-learning view of MLflow's UI).
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import logging
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import pandas as pd

from flows.registry import PIPELINE, load_stages, resolve_config_path, stage_keys
from tasks._stage import StageSpec, default_store
from tasks.settings import get_settings
from tasks.store import ArtifactStore, Manifest
from tasks.tracking import Tracker, run_url

log = logging.getLogger("ilcirl.report")

#: where ``ilcirl ui`` serves the embedded store by default (links of a report need one)
DEFAULT_UI = "http://127.0.0.1:5000"


class ReportError(RuntimeError):
    """The report cannot be built (unknown run, missing artifact...)."""


@dataclass(frozen=True)
class StageEntry:
    """One stage of the report.

    Attributes
    ----------
    name, key
        The stage and its artifact key.
    status
        For a config: ``stored``, ``missing`` or ``corrupt``. For a run: ``computed`` or
        ``taken from store`` (what the run did), ``not run``, with ``, artifact <status>``
        appended when the artifact is no longer valid.
    manifest
        The verified manifest, if the artifact is in the store.
    run_id
        The stage's MLflow child run, for a run's report.
    """

    name: str
    key: str
    status: str
    manifest: Manifest | None
    run_id: str | None = None


@cache
def _specs() -> dict[str, StageSpec]:
    from flows.registry import STAGES

    return {st.spec.name: st.spec for st in load_stages(list(STAGES))}


def stages_from_config(
    config_path: str, overrides: list[str] | None = None
) -> tuple[dict[str, Any], list[StageEntry]]:
    """Stage keys of a config (nothing runs) and their lookup in the store."""
    from ilcirl_core.config import load_config

    cfg = load_config(resolve_config_path(config_path), list(overrides or []))
    stages = load_stages()
    keys = stage_keys(stages, cfg)
    store = default_store()
    out = []
    for st in stages:
        name = st.spec.name
        found = store.lookup(name, keys[name])
        status = "stored" if found.status == "hit" else found.status
        out.append(StageEntry(name, keys[name], status, found.manifest))
    return cfg.model_dump(mode="json"), out


def stages_from_run(run_id: str) -> tuple[dict[str, Any], list[StageEntry], str, str]:
    """The config, stages, run id and experiment id of an MLflow pipeline run.

    ``run_id`` may be a unique prefix of the run id.
    """
    tracker = Tracker()
    client = tracker.client
    settings = get_settings()
    exp = client.get_experiment_by_name(settings.experiment)
    if exp is None:
        raise ReportError(
            f"no MLflow experiment {settings.experiment!r} at {settings.mlflow_tracking_uri}"
        )
    runs = client.search_runs([exp.experiment_id], "tags.kind = 'pipeline'", max_results=5000)
    match = [r for r in runs if r.info.run_id.startswith(run_id)]
    if not match:
        others = client.search_runs(
            [exp.experiment_id], "tags.kind != 'pipeline'", max_results=5000
        )
        kinds = sorted(
            {r.data.tags.get("kind", "?") for r in others if r.info.run_id.startswith(run_id)}
        )
        if kinds:
            raise ReportError(
                f"run {run_id!r} is a {' or '.join(kinds)} run, not a pipeline run; a report "
                "is of a pipeline run (a sweep's summary is data/sweeps/<key>/summary.md, "
                "named in its log)"
            )
    if len(match) != 1:
        raise ReportError(
            f"run {run_id!r} matches {len(match)} pipeline runs; give the id "
            "shown by `ilcirl run` (or a unique prefix)"
        )
    run = match[0]
    cfg = json.loads(Path(client.download_artifacts(run.info.run_id, "config.json")).read_text())
    children = client.search_runs(
        [exp.experiment_id], f"tags.`mlflow.parentRunId` = '{run.info.run_id}'"
    )
    by_stage = {c.data.tags.get("stage"): c for c in children}
    store = default_store()
    out = []
    for name in [*PIPELINE, *sorted(n for n in by_stage if n and n not in PIPELINE)]:
        c = by_stage.get(name)
        if c is None:
            out.append(StageEntry(name, "", "not run", None))
            continue
        key = c.data.tags["artifact_key"]
        found = store.lookup(name, key)
        status = "taken from store" if c.data.tags.get("cache_hit") == "true" else "computed"
        if found.status != "hit":
            status = f"{status}, artifact {found.status}"
        out.append(StageEntry(name, key, status, found.manifest, c.info.run_id))
    return cfg, out, run.info.run_id, str(exp.experiment_id)


def _table(df: pd.DataFrame, max_rows: int = 60) -> str:
    """``df``'s first ``max_rows`` rows as an HTML table, without its index.

    The columns' name is dropped (a pivot's ``method``, say): ``to_html`` would print it
    as a header over an empty column.
    """
    df = df.head(max_rows).set_axis(df.columns.set_names([None] * df.columns.nlevels), axis=1)
    return df.to_html(
        index=False, float_format=lambda v: f"{v:.4g}", border=0, classes="tbl", na_rep="–"
    )


def _key_tables(name: str, tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, str]]:
    """(title, html) of the tables the stage's own ``report`` hook picks for a reader."""
    spec = _specs().get(name)
    if spec is None or spec.report is None:
        return []
    return [(title, _table(df, 80)) for title, df in spec.report(tables)]


def _figures_html(store: ArtifactStore, manifest: Manifest) -> str:
    parts = []
    for rel in sorted(r for r in manifest["files"] if r.startswith("figures/")):
        data = base64.b64encode(store.read_file(manifest, rel)).decode()
        stem = Path(rel).stem
        parts.append(
            f'<figure><img alt="{html.escape(stem)}" '
            f'src="data:image/png;base64,{data}"><figcaption>'
            f"{html.escape(stem)}</figcaption></figure>"
        )
    return "\n".join(parts)


_CSS = """
body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table.tbl{border-collapse:collapse;font-size:.85em;margin:.5em 0}
table.tbl td,table.tbl th{border:1px solid #ddd;padding:2px 6px;text-align:right}
figure{display:inline-block;margin:.5em;vertical-align:top}figure img{max-width:560px}
figcaption{font-size:.8em;color:#555;text-align:center}code{background:#f4f4f4;padding:1px 4px}
details pre{background:#f8f8f8;padding:.5em;overflow:auto;font-size:.8em}
"""


def _status_table(entries: list[StageEntry], ui: str, experiment_id: str | None) -> str:
    rows = []
    for e in entries:
        m = e.manifest or {}
        link = ""
        if e.run_id and experiment_id:
            url = html.escape(run_url(ui, experiment_id, e.run_id))
            link = f'<a href="{url}">MLflow run</a>'
        rows.append(
            "<tr>"
            + "".join(
                f"<td>{v}</td>"
                for v in (
                    html.escape(e.name),
                    html.escape(e.status),
                    html.escape(e.key[:16]),
                    html.escape(str(m.get("compute_seconds", "–"))),
                    html.escape(str(m.get("created_at", ""))),
                    link,
                )
            )
            + "</tr>"
        )
    head = "".join(f"<th>{h}</th>" for h in ("stage", "status", "key", "compute s", "created", ""))
    return f"<table class='tbl'><tr>{head}</tr>{''.join(rows)}</table>"


def render_html(
    title: str,
    config: Mapping[str, Any],
    entries: list[StageEntry],
    store: ArtifactStore,
    experiment_id: str | None = None,
) -> str:
    """The report page for ``entries`` (tables and figures read from ``store``)."""
    ui = Tracker().ui_address or DEFAULT_UI
    body = [
        f"<h1>{html.escape(title)}</h1>",
        f"<p>generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from the artifact store "
        f"<code>{html.escape(str(store.root))}</code>; nothing was recomputed. MLflow links "
        f"open <code>{html.escape(ui)}</code> (<code>ilcirl ui</code> serves it).</p>",
        "<h2>Stages</h2>",
        _status_table(entries, ui, experiment_id),
        "<details><summary>configuration</summary><pre>"
        f"{html.escape(json.dumps(config, indent=2))}</pre></details>",
    ]
    for e in entries:
        if e.manifest is None:
            continue
        tables = store.load_tables(e.manifest)
        body.append(f"<h2>{html.escape(e.name)}</h2>")
        for t, h in _key_tables(e.name, tables):
            body.append(f"<h3>{html.escape(t)}</h3>{h}")
        body.append(_figures_html(store, e.manifest))
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
        f"</title><style>{_CSS}</style></head><body>{''.join(body)}</body></html>"
    )


def names_a_config(run: str) -> bool:
    """Whether ``ilcirl report``'s ``run`` is a config file (else a pipeline run id)."""
    return run.endswith((".yaml", ".yml")) or Path(run).is_file()


def build_report(
    run: str, overrides: list[str] | None = None, out: Path | str | None = None
) -> Path:
    """Write the HTML report of ``run`` (an MLflow pipeline run id or a config path).

    ``out`` is the file to write, or a folder to write the default file name into: an
    existing folder, or a path that ends with ``/`` (created if missing). A config report
    with overrides is named after the config and a hash of its values
    (``config-quick-1a2b3c4d.html``), so it does not replace the plain config's.

    Returns
    -------
    Path
        The written file, ``data/reports/<run or config name>.html`` by default.

    Raises
    ------
    ReportError
        If the run is unknown or none of its stages is in the artifact store.
    """
    store = default_store()
    experiment_id = None
    if names_a_config(run):
        config, entries = stages_from_config(run, overrides)
        name, title = f"config-{config['name']}", f"ilcirl report: config {config['name']}"
        if overrides:
            digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
            name, title = f"{name}-{digest[:8]}", f"{title} with {' '.join(overrides)}"
    else:
        config, entries, run_id, experiment_id = stages_from_run(run)
        name, title = f"run-{run_id}", f"ilcirl report: pipeline run {run_id}"
    if not any(e.manifest for e in entries):
        raise ReportError(
            f"no stage of {run!r} is in the artifact store {store.root}; run the pipeline first"
        )
    missing = [e.name for e in entries if not e.manifest and e.status != "not run"]
    if missing:
        log.warning(
            "%d of %d stages are not in the artifact store (%s): the report marks them missing",
            len(missing),
            len(entries),
            ", ".join(missing),
        )
    folder = out is None or str(out).endswith(("/", os.sep)) or Path(out).is_dir()
    target = Path(out) if out is not None else get_settings().data_dir / "reports"
    if folder:  # the default name in it
        target = target / f"{name}.html"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(render_html(title, config, entries, store, experiment_id))
    return target
