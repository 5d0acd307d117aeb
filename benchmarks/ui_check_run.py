"""Check in headless Chromium what MLflow's UI shows of one real pipeline run.

Runs ``configs/quick.yaml`` (tiny sizes) in a subprocess on a temporary data folder,
starts ``ilcirl ui`` on it (helpers of ``benchmarks/ui_check.py``) and drives headless
Chromium through the DevTools protocol, so it can click what MLflow folds away. Each page
gets a screenshot and its DOM dumped, and is checked against MLflow's REST API of the same
server:

* the address ``ilcirl ui`` prints: MLflow's machine-learning runs table of the
  experiment, showing the pipeline run and counting as many runs as ``runs/search`` lists
  (what ``benchmarks/ui_check.py`` checks on a store made without a pipeline run);
* a stage run's page (``#/experiments/<id>/runs/<run id>``, the ``online`` stage): the
  ``Datasets`` row shows the first dataset and ``+N`` for the rest; after clicking
  ``+N``, every dataset name (``<stage>/<table>``) that ``runs/get`` lists is on the page;
* the ``compare`` run's artifact view
  (``#/experiments/<id>/runs/<run id>/artifacts/tables/comparison.json``): the logged
  table's path and its columns (as ``get-artifact`` returns them) are on the page;
* the registered model (``#/models/ilcirl-quick``): its name and the versions that
  ``registered-models/get`` lists; the model version (``#/models/ilcirl-quick/versions/1``):
  after unfolding ``Inputs (n)``, the signature's input columns as the ``MLmodel`` file of
  the version's logged model (REST) has them.

Run::

    .venv/bin/python benchmarks/ui_check_run.py [--out DIR]

Needs Debian's ``chromium``. Exit code 0 when every check holds.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ui_check import CHROMIUM_FLAGS, REPO, report, running_ui, runs_table_checks, ui_env

CONFIG = "quick"
SMALL = ("online.episodes=2", "ilc.batches=2", "pretrain.episodes=1", "pretrain.bc_batches=3")
#: the stage whose run page is checked for its datasets (its own tables and upstream ones)
DATASET_STAGE = "online"
#: flags of ``CHROMIUM_FLAGS`` that do not apply to a browser driven over DevTools
_NOT_DRIVEN = ("--virtual-time-budget",)
#: taller than the window of ``ui_check.py``: the unfolded lists fit in the screenshot
VIEWPORT = (1400, 1300)


def run_pipeline(data: Path) -> None:
    """One real pipeline run of ``configs/quick.yaml`` (small sizes) on the data folder."""
    cmd = [sys.executable, "-m", "flows.cli", "run", "--config", f"configs/{CONFIG}.yaml"]
    for o in SMALL:
        cmd += ["--set", o]
    t0 = time.monotonic()
    res = subprocess.run(
        cmd, cwd=REPO, env=ui_env(data), capture_output=True, text=True, timeout=900
    )
    if res.returncode != 0:
        raise SystemExit(f"the pipeline run failed:\n{res.stdout[-3000:]}{res.stderr[-3000:]}")
    print(f"pipeline run of configs/{CONFIG}.yaml: {time.monotonic() - t0:.0f} s")


def rest(base: str, endpoint: str, body: dict[str, Any] | None = None, **query: str) -> Any:
    """A call to MLflow's REST API: GET with ``query``, or POST of ``body`` as JSON."""
    url = f"{base}/{endpoint}"
    if query:
        url += "?" + urllib.parse.urlencode(query)
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as resp:
        raw = resp.read()
    return raw.decode() if endpoint.endswith(("get-artifact", "files")) else json.loads(raw)


class Browser:
    """One tab of headless Chromium driven over the DevTools protocol (``websockets``)."""

    def __init__(self, profile: Path) -> None:
        exe = shutil.which("chromium") or shutil.which("chromium-browser")
        if exe is None:
            raise SystemExit("chromium not found: apt-get install -y chromium chromium-driver")
        flags = [f for f in CHROMIUM_FLAGS if not f.startswith(_NOT_DRIVEN)]
        cmd = [exe, *flags, f"--user-data-dir={profile}", "--remote-debugging-port=0"]
        self.proc = subprocess.Popen(
            [*cmd, "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        port_file = profile / "DevToolsActivePort"
        end = time.monotonic() + 60
        while not (port_file.is_file() and port_file.read_text().strip()):
            if time.monotonic() > end or self.proc.poll() is not None:
                raise SystemExit("chromium did not open its DevTools port")
            time.sleep(0.2)
        port = port_file.read_text().split()[0]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            tab = next(t for t in json.load(r) if t["type"] == "page")
        from websockets.sync.client import connect

        self.ws = connect(tab["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        self._id = 0
        w, h = VIEWPORT
        self.send(
            "Emulation.setDeviceMetricsOverride",
            width=w,
            height=h,
            deviceScaleFactor=1,
            mobile=False,
        )

    def send(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:  # events interleave with the answer
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg["result"])

    def js(self, expr: str) -> Any:
        res = self.send("Runtime.evaluate", expression=expr, returnByValue=True)
        return res["result"].get("value")

    def goto(self, url: str) -> None:
        self.send("Page.navigate", url=url)

    def wait_for(self, texts: list[str], timeout: float = 90) -> bool:
        """Wait until the page's text holds each of ``texts``; whether it did."""
        expr = f"{json.dumps(texts)}.every(t => document.body.innerText.includes(t))"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.js(expr):
                return True
            time.sleep(0.5)
        return False

    def click(self, pattern: str) -> bool:
        """Click the innermost element whose whole text matches the regex ``pattern``."""
        expr = f"""(() => {{
            const re = new RegExp({json.dumps(pattern)});
            const hits = [...document.querySelectorAll('body *')].filter(
                e => re.test((e.textContent || '').trim()));
            const el = hits.find(e => ![...e.children].some(c => hits.includes(c)));
            if (!el) return false;
            el.scrollIntoView({{block: 'center'}});
            el.click();
            return true;
        }})()"""
        return bool(self.js(expr))

    def capture(self, out: Path, name: str) -> tuple[str, Path]:
        """Screenshot ``<name>.png`` and DOM ``<name>.html`` into ``out``: (DOM, screenshot)."""
        time.sleep(1.5)  # let the last render settle
        shot = out / f"{name}.png"
        shot.write_bytes(base64.b64decode(self.send("Page.captureScreenshot")["data"]))
        dom = str(self.js("document.documentElement.outerHTML"))
        (out / f"{name}.html").write_text(dom)
        print(f"screenshot: {shot}")
        return dom, shot

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@contextlib.contextmanager
def browser(profile: Path) -> Iterator[Browser]:
    b = Browser(profile)
    try:
        yield b
    finally:
        b.close()


def _shot_ok(shot: Path) -> bool:
    return shot.is_file() and shot.stat().st_size > 10_000


def check_runs_table(b: Browser, url: str, n_runs: int, out: Path) -> dict[str, bool]:
    """The printed address opens the runs table: the pipeline run on it, ``n_runs`` counted."""
    name = f"pipeline-{CONFIG}"
    b.goto(url)
    shown = b.wait_for([name, "matching runs"])
    dom, shot = b.capture(out, "ilcirl-ui")
    return {
        f"the runs table loaded with {name!r} on it": shown,
        **runs_table_checks(url, dom, name, n_runs),
        "a screenshot of the runs table": _shot_ok(shot),
    }


def check_datasets(
    b: Browser, base: str, ui: str, exp: str, run: dict[str, Any], out: Path
) -> dict[str, bool]:
    """The stage run's page shows the datasets ``runs/get`` lists."""
    run_id = run["info"]["run_id"]
    got = rest(base, "api/2.0/mlflow/runs/get", run_id=run_id)["run"]
    names = [d["dataset"]["name"] for d in got.get("inputs", {}).get("dataset_inputs", [])]
    url = f"{ui}/#/experiments/{exp}/runs/{run_id}?workflowType=machine_learning"
    print(f"stage run page: {url}")
    b.goto(url)
    first = b.wait_for(["Datasets", names[0]]) if names else False
    more = f"+{len(names) - 1}"
    row = b.js("document.body.innerText").count(more) > 0
    opened = b.click(rf"^\{more}$") and b.wait_for(names[1:], timeout=30)
    dom, shot = b.capture(out, f"run-{DATASET_STAGE}-datasets")
    missing = [n for n in names if n not in dom]
    return {
        f"REST lists datasets of the {DATASET_STAGE} run ({len(names)})": len(names) > 1,
        f"its page shows the first dataset {names[0] if names else None!r}": first,
        f"its Datasets row shows {more!r} for the others": row,
        f"after clicking {more!r} all {len(names)} dataset names are in the DOM"
        + (f" (missing {missing})" if missing else ""): opened and not missing,
        "a screenshot of the stage run page": _shot_ok(shot),
    }


def check_comparison(
    b: Browser, base: str, ui: str, exp: str, run: dict[str, Any], out: Path
) -> dict[str, bool]:
    """The compare run's artifact view shows ``tables/comparison.json``."""
    run_id, path = run["info"]["run_id"], "tables/comparison.json"
    listed = rest(base, "api/2.0/mlflow/artifacts/list", run_id=run_id, path="tables")
    files = [f["path"] for f in listed.get("files", [])]
    table = json.loads(rest(base, "get-artifact", path=path, run_uuid=run_id))
    columns = list(table.get("columns", []))
    url = f"{ui}/#/experiments/{exp}/runs/{run_id}/artifacts/{path}?workflowType=machine_learning"
    print(f"compare run artifact view: {url}")
    b.goto(url)
    first_row = [str(v) for v in (table.get("data") or [[]])[0]][:3]
    # the rendered table's text: its cells one a line, the header first
    shown = b.wait_for([path, "\n".join(columns)])
    row = "\n".join(first_row) in b.js("document.body.innerText")
    dom, shot = b.capture(out, "run-compare-comparison-table")
    return {
        f"REST lists {path} among the compare run's artifacts": path in files,
        f"the artifact view shows {path}": path in dom,
        f"it shows the table's {len(columns)} columns {columns} as its header": shown
        and bool(columns),
        f"it shows the first row's leading cells {first_row}": row,
        "a screenshot of the artifact view": _shot_ok(shot),
    }


def check_model(b: Browser, base: str, ui: str, out: Path) -> dict[str, bool]:
    """The registered model's page and its version's page (signature inputs)."""
    name = f"ilcirl-{CONFIG}"
    model = rest(base, "api/2.0/mlflow/registered-models/get", name=name)["registered_model"]
    found = rest(base, "api/2.0/mlflow/model-versions/search", filter=f"name='{name}'")
    versions = sorted(int(v["version"]) for v in found.get("model_versions", []))
    latest = max(int(v["version"]) for v in model.get("latest_versions", [{"version": 0}]))
    url = f"{ui}/#/models/{urllib.parse.quote(name)}"
    print(f"registered model page: {url}")
    b.goto(url)
    listed = b.wait_for([name, *(f"Version {v}" for v in versions)])
    dom, shot = b.capture(out, "model-page")
    checks = {
        f"REST has model {name!r} with versions {versions}": bool(versions)
        and latest == versions[-1],
        f"its page shows {name!r} and Version {versions}": listed and name in dom,
        "a screenshot of the model page": _shot_ok(shot),
    }
    if not versions:
        return checks
    version = next(v for v in found["model_versions"] if int(v["version"]) == versions[-1])
    model_id = version["source"].removeprefix("models:/")
    mlmodel = rest(
        base,
        f"ajax-api/2.0/mlflow/logged-models/{model_id}/artifacts/files",
        artifact_file_path="MLmodel",
    )
    import yaml

    signature = yaml.safe_load(mlmodel).get("signature") or {}
    spec = json.loads(signature.get("inputs") or "[]")
    inputs = [c["name"] for c in spec]
    # the unfolded schema's text: per column "<name> (required)" then its type
    rows = "\n".join(
        f"{c['name']}{' (required)' if c.get('required', True) else ''}\n{c['type']}" for c in spec
    )
    url = f"{ui}/#/models/{urllib.parse.quote(name)}/versions/{version['version']}"
    print(f"model version page: {url}")
    b.goto(url)
    schema = b.wait_for(["Schema", f"Inputs ({len(inputs)})"])
    unfolded = b.click(rf"^Inputs \({len(inputs)}\)$") and b.wait_for([rows], timeout=30)
    dom, shot = b.capture(out, "model-version-page")
    return checks | {
        f"REST (MLmodel of {model_id}) has signature inputs {inputs}": bool(inputs),
        f"the version page shows Version {version['version']} and Inputs ({len(inputs)})": schema
        and f"Version {version['version']}" in b.js("document.body.innerText"),
        f"unfolded, it lists the input columns {inputs} with their types": unfolded,
        "a screenshot of the model version page": _shot_ok(shot),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="folder for the screenshots")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="ilcirl-ui-run-"))
    out = args.out or work
    out.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    run_pipeline(data)
    failures: list[str] = []
    with running_ui(data) as (url, base), browser(work / "profile") as b:
        ui, exp = url.split("/#/")[0], url.split("/#/experiments/")[1].split("/")[0]
        runs = rest(
            base, "api/2.0/mlflow/runs/search", {"experiment_ids": [exp], "max_results": 1000}
        ).get("runs", [])
        by_stage = {}
        for r in runs:
            tags = {t["key"]: t["value"] for t in r["data"].get("tags", [])}
            if tags.get("kind") == "stage":
                by_stage[tags["stage"]] = r
        pipelines = [r for r in runs if r["info"]["run_name"] == f"pipeline-{CONFIG}"]
        report(
            {
                f"REST lists one pipeline run and the stage runs {sorted(by_stage)}": len(pipelines)
                == 1
                and {DATASET_STAGE, "compare"} <= set(by_stage)
            },
            failures,
        )
        report(check_runs_table(b, url, len(runs), out), failures)
        if DATASET_STAGE in by_stage:
            report(check_datasets(b, base, ui, exp, by_stage[DATASET_STAGE], out), failures)
        if "compare" in by_stage:
            report(check_comparison(b, base, ui, exp, by_stage["compare"], out), failures)
        report(check_model(b, base, ui, out), failures)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
