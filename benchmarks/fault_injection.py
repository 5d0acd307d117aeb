"""Fault injection: damage the store, kill runs, race a refresh, feed bad configs.

Every fault is applied to a real ``ilcirl run`` of ``configs/quick.yaml`` (small
overrides, a data folder of its own) and classified:

- **detected**: the run said what was wrong (a "stored artifact is corrupt" line naming
  the file, or a one-line error naming the cause);
- **recovered**: afterwards the store verifies, the damaged stage holds the values it had
  before the fault, MLflow tracked the verified values, no process or run is left over;
- **silently wrong**: the run succeeded and used or tracked a damaged value, or left a
  wrong result behind;
- **stuck**: a command did not end within its time limit.

Run (about 4-5 minutes on 2 cores, 7 with ``--jobs 1``)::

    .venv/bin/python benchmarks/fault_injection.py [--workdir DIR] [--jobs 2]

The faults form two independent streams, each on data folders of its own: the damage,
tracking-store and refresh-race rows on the reference run's folder; the kill rows, the
two cold runs and the bad inputs on theirs. ``--jobs 2`` (the default) runs the two
streams at the same time; the disk faults come last, alone (they mount and unmount). It
prints one row per fault and a total, in the same order whatever ``--jobs``; the exit
code is 1 if anything was silently wrong or stuck. Disk-full and read-only cases mount a
small tmpfs and need root; without it they are reported as not tried.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
ILCIRL = Path(sys.executable).with_name("ilcirl")
QUICK = REPO / "configs" / "quick.yaml"
SMALL = ["--set", "online.episodes=2", "--set", "ilc.batches=2", "--set", "pretrain.episodes=1"]
STAGES = ("rto", "ltv", "ilc_study", "pretrain", "online", "baseline", "compare")
#: one damaged file per artifact kind, each in another stage
TARGETS = {
    "table": ("ltv", "lifted.parquet"),
    "series": ("ilc_study", "series.parquet"),
    "blob": ("pretrain", "blobs/agent.zip"),
    "figure": ("rto", "figures/trajectory.png"),
    "manifest": ("compare", "manifest.json"),
}
TIMEOUT = 900


@dataclass
class Row:
    """One fault of the matrix and what became of it."""

    fault: str
    tried: int = 0
    detected: int = 0
    recovered: int = 0
    silently_wrong: int = 0
    stuck: int = 0
    notes: list[str] = field(default_factory=list)


def log(msg: str) -> None:
    who = threading.current_thread().name
    print(f"[{time.strftime('%H:%M:%S')}] {who}: {msg}", file=sys.stderr, flush=True)


def env_for(data: Path, **extra: str) -> dict[str, str]:
    """A run's environment on ``data``: one stage after the other unless ``extra`` says
    otherwise (the kill points and the refresh race follow the pipeline's order; the
    stages side by side have a kill point of their own)."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "PREFECT_", "MLFLOW_"))
    }
    return {**env, "ILCIRL_DATA_DIR": str(data), "ILCIRL_WORKERS": "1", **extra}


def ilcirl(
    data: Path, *args: str, env: dict[str, str] | None = None, timeout: float = TIMEOUT
) -> subprocess.CompletedProcess[str] | None:
    """Run ``ilcirl`` to the end; ``None`` if it did not end in time (stuck)."""
    try:
        return subprocess.run(
            [str(ILCIRL), *args],
            env=env or env_for(data),
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return None


def run_args(*more: str) -> list[str]:
    return ["run", "--config", str(QUICK), *SMALL, *more]


# ------------------------------------------------------------------------ observations
def store(data: Path) -> Any:
    """The artifact store of ``data`` (imported here: the script starts without it)."""
    from tasks.store import ArtifactStore

    return ArtifactStore(data / "artifacts")


def keys_of(cfg_overrides: list[str]) -> dict[str, str]:
    from flows.registry import load_stages, stage_keys
    from ilcirl_core.config import load_config

    ov = [v for v in cfg_overrides if not v.startswith("--")]
    return stage_keys(load_stages(), load_config(QUICK, ov))


KEYS: dict[str, str] = {}


def _is_time(metric: str) -> bool:
    """A measured duration (it differs between two runs of the same computation)."""
    return "wall" in metric or metric.endswith(("_s", "_seconds"))


def snapshot(data: Path) -> dict[str, dict]:
    """Per stage: its metrics (wall times left out) and the tables, from the verified store."""
    st = store(data)
    out = {}
    for name in STAGES:
        found = st.lookup(name, KEYS[name])
        if found.manifest is None:
            out[name] = {"status": found.status}
            continue
        metrics = {k: v for k, v in found.manifest["metrics"].items() if not _is_time(k)}
        out[name] = {"status": "hit", "metrics": metrics, "manifest": found.manifest}
    return out


def same_values(a: dict, b: dict) -> bool:
    """Metrics equal to 1e-9 (relative); ``None`` equals ``None``."""
    if set(a) != set(b):
        return False
    for k, v in a.items():
        w = b[k]
        if (v is None) != (w is None):
            return False
        if v is not None and abs(v - w) > 1e-9 * max(1.0, abs(v), abs(w)):
            return False
    return True


def leftovers(data: Path) -> list[str]:
    """Processes still running for ``data`` (their environment names it; Linux /proc)."""
    marker = f"ILCIRL_DATA_DIR={data}".encode()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if marker in (entry / "environ").read_bytes().split(b"\0"):
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()[:100]
                out.append(f"{entry.name} {cmd}")
        except OSError:
            continue
    return out


def wait_no_leftovers(data: Path, timeout_s: float = 20) -> list[str]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        left = leftovers(data)
        if not left:
            return []
        time.sleep(0.3)
    return leftovers(data)


def tracked_ok(data: Path, stage: str, manifest: dict) -> bool:
    """The newest pipeline run's child for ``stage`` carries the verified manifest's values."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{data}/mlflow.db")
    exp = client.get_experiment_by_name("ilcirl")
    parent = client.search_runs(
        [exp.experiment_id], "tags.kind = 'pipeline'", order_by=["start_time DESC"]
    )[0]
    children = client.search_runs(
        [exp.experiment_id],
        f"tags.`mlflow.parentRunId` = '{parent.info.run_id}' and tags.stage = '{stage}'",
    )
    if len(children) != 1 or children[0].data.tags["artifact_key"] != manifest["key"]:
        return False
    got = children[0].data.metrics
    return all(
        v is None or abs(got.get(k, float("nan")) - v) <= 1e-9 * max(1.0, abs(v))
        for k, v in manifest["metrics"].items()
    )


def runs_left_running(data: Path) -> tuple[int, int]:
    """(MLflow runs RUNNING, Prefect flow runs RUNNING or PENDING)."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{data}/mlflow.db")
    exp = client.get_experiment_by_name("ilcirl")
    ml = len(client.search_runs([exp.experiment_id], "attributes.status = 'RUNNING'"))
    with sqlite3.connect(data / "prefect" / "prefect.db") as db:
        pf = db.execute(
            "SELECT count(*) FROM flow_run WHERE state_type IN ('RUNNING', 'PENDING')"
        ).fetchone()[0]
    return ml, pf


# ------------------------------------------------------------------------------ damage
def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    i = len(data) // 2
    data[i : i + 8] = bytes(b ^ 0xFF for b in data[i : i + 8])
    path.write_bytes(bytes(data))


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])


def delete(path: Path) -> None:
    path.unlink()


def edit_number(path: Path) -> None:
    """Change one digit of the manifest's first metric; the manifest stays valid JSON."""
    text = path.read_text()
    first = next(k for k, v in json.loads(text)["metrics"].items() if v is not None)
    m = re.search(rf'("{re.escape(first)}": -?)(\d)', text)
    assert m is not None, f"metric {first} not found"
    digit = str((int(m[2]) + 1) % 10)
    path.write_text(text[: m.start(2)] + digit + text[m.end(2) :])
    json.loads(path.read_text())


def non_utf8(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:20] + b"\xff\xfe" + data[22:])


def damage_matrix(data: Path, rows: list[Row]) -> None:
    """Flip, truncate and delete one file of each kind; edit and mis-encode a manifest."""
    reference = snapshot(data)
    plans: list[tuple[str, Callable[[Path], None], dict[str, tuple[str, str]]]] = [
        (name, fn, TARGETS)
        for name, fn in (("flip", flip), ("truncate", truncate), ("delete", delete))
    ]
    plans.append(("edit a number (valid JSON)", edit_number, {"manifest": TARGETS["manifest"]}))
    plans.append(("non-UTF-8 byte", non_utf8, {"manifest": ("ltv", "manifest.json")}))
    for how, fn, targets in plans:
        st = store(data)
        for stage, rel in targets.values():
            fn(st.path(stage, KEYS[stage]) / rel)
        log(f"damage: {how} of {', '.join(f'{k} ({s}/{r})' for k, (s, r) in targets.items())}")
        res = ilcirl(data, *run_args())
        after = snapshot(data)
        for kind, (stage, rel) in targets.items():
            row = Row(f"{how}: {kind} ({stage}/{rel})", tried=1)
            rows.append(row)
            if res is None:
                row.stuck = 1
                continue
            text = res.stdout + res.stderr
            said = re.search(rf"{stage} \[[0-9a-f]+\]: stored artifact is corrupt \(([^)]*)", text)
            row.detected = int(bool(said) and rel.split("/")[-1] in said[1])
            ok_store = all(after[s]["status"] == "hit" for s in STAGES)
            same = ok_store and same_values(reference[stage]["metrics"], after[stage]["metrics"])
            tracked = ok_store and tracked_ok(data, stage, after[stage]["manifest"])
            if res.returncode == 0 and same and tracked and not leftovers(data):
                row.recovered = 1
            if res.returncode == 0 and (not row.detected or not tracked):
                row.silently_wrong = 1
            if not row.recovered:
                row.notes.append(f"rc={res.returncode}: {text[-400:]}")


def mlflow_damage(data: Path, rows: list[Row]) -> None:
    """Damaged tracking store: refused before compute, artifacts untouched; the advice works."""
    row = Row("MLflow SQLite: 8 bytes of a b-tree page overwritten", tried=1)
    rows.append(row)
    db = data / "mlflow.db"
    before = snapshot(data)
    raw = bytearray(db.read_bytes())
    raw[2 * 4096 : 2 * 4096 + 8] = b"\xff" * 8
    db.write_bytes(bytes(raw))
    res = ilcirl(data, *run_args())
    if res is None:
        row.stuck = 1
        return
    row.detected = int(res.returncode == 2 and f"the MLflow store {db} is damaged" in res.stderr)
    untouched = all(before[s].get("manifest") == snapshot(data)[s].get("manifest") for s in STAGES)
    db.rename(db.with_name("mlflow.db.damaged"))  # what the message says to do
    again = ilcirl(data, *run_args())
    if again is None:
        row.stuck = 1
        return
    computed = "computing" in again.stdout + again.stderr
    if again.returncode == 0 and untouched and not computed:
        row.recovered = 1
    if res.returncode == 0:
        row.silently_wrong = 1


# ------------------------------------------------------------------------------- kills
KILL_POINTS = [
    ("Prefect server starting", r"starting a temporary Prefect server"),
    ("flow run begun", r"Beginning flow run"),
    ("rto computing", r"rto \[[0-9a-f]+\]: not in store, computing"),
    ("ltv computing", r"ltv \[[0-9a-f]+\]: not in store, computing"),
    ("ilc_study computing", r"ilc_study \[[0-9a-f]+\]: not in store, computing"),
    ("pretrain computing", r"pretrain \[[0-9a-f]+\]: not in store, computing"),
    ("online computing", r"online \[[0-9a-f]+\]: not in store, computing"),
    ("baseline computing", r"baseline \[[0-9a-f]+\]: not in store, computing"),
    ("compare computing", r"compare \[[0-9a-f]+\]: not in store, computing"),
    ("run report being written", r"pipeline done|run report"),
]


#: the environment of the side-by-side kill point: two stage processes
SIDE_BY_SIDE = {"ILCIRL_WORKERS": "2"}


def kill_at(data: Path, pattern: str, timeout_s: float = 600, **extra: str) -> str:
    """Start a run, kill -9 its main process when ``pattern`` appears; return the outcome."""
    proc = subprocess.Popen(
        [str(ILCIRL), *run_args()],
        env=env_for(data, **extra),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    end = time.monotonic() + timeout_s
    for line in proc.stdout:
        if re.search(pattern, line):
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return "killed"
        if time.monotonic() > end:
            break
    proc.kill()
    rest = proc.communicate()[0]
    if time.monotonic() > end:
        return "stuck"
    return f"ended (rc {proc.returncode}) before the point: {rest[-300:]}"


def kill_writer_mid_write(data: Path) -> bool:
    """kill -9 a process inside ``ArtifactStore.write`` (its temporary folder half full)."""
    code = f"""
import sys, time
sys.path.insert(0, {str(REPO)!r})
import pandas as pd
import tasks.artifact as a
import tasks.store as s
from ilcirl_core.stages import StageOutput
real = a.write_parquet
def slow(df, path, meta):
    out = real(df, path, meta)
    print("written", path.name, flush=True)
    time.sleep(60)
    return out
a.write_parquet = slow
st = s.ArtifactStore({str(data / "artifacts")!r})
out = StageOutput(tables={{"a": pd.DataFrame({{"x": [1.0]}}), "b": pd.DataFrame({{"x": [2.0]}})}})
st.write("victim", "e" * 64, out, version=1, config={{}}, upstream={{}})
"""
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env_for(data)
    )
    assert proc.stdout is not None
    proc.stdout.readline()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    tmp = data / "artifacts" / "victim" / ".tmp"
    return tmp.is_dir() and any(tmp.iterdir())


def kill_matrix(data: Path, reference: Callable[[], dict], rows: list[Row]) -> None:
    """kill -9 of the main process at each point of a run, on one fresh data folder.

    The runs compute one stage after the other, and each killed run gets one stage further
    than the one before (the stages it completed are stored), so the points follow the
    pipeline from the server start to the report; the run after the ``ltv`` point computes
    with two stage processes and is killed while they compute (its workers must go with
    it, and the next run finds the stages they did not store missing).
    After each kill no process of the run may be left; at the end one more run must
    complete with every stage verified and equal to the reference (``reference()``, which
    may wait for the reference run of the other stream), and no run may still be RUNNING
    in MLflow or Prefect.
    """
    kill_rows = []
    points = [(w, p, {}) for w, p in KILL_POINTS]
    after_ltv = next(i for i, (w, _, _) in enumerate(points) if w == "ltv computing") + 1
    side = ("stages computing side by side", r"computing in a stage process", SIDE_BY_SIDE)
    points.insert(after_ltv, side)
    for what, pattern, extra in points:
        row = Row(f"kill -9 of the main process: {what}", tried=1)
        rows.append(row)
        kill_rows.append(row)
        log(f"kill -9 at: {what}")
        outcome = kill_at(data, pattern, **extra)
        if outcome == "stuck":
            row.stuck = 1
            continue
        row.detected = int(outcome == "killed")
        if outcome != "killed":
            row.notes.append(outcome)
        left = wait_no_leftovers(data)
        if left:
            row.notes.append(f"left running: {left}")
    row = Row("kill -9 of a writer inside ArtifactStore.write", tried=1)
    rows.append(row)
    kill_rows.append(row)
    row.detected = int(kill_writer_mid_write(data))
    log("run after the kills")
    res = ilcirl(data, *run_args())
    if res is None:
        for r in kill_rows:
            r.stuck = 1
        return
    ml, pf = runs_left_running(data)
    after, ref = snapshot(data), reference()
    ok = all(after[s]["status"] == "hit" for s in STAGES)
    same = ok and all(same_values(ref[s]["metrics"], after[s]["metrics"]) for s in STAGES)
    tmp = list((data / "artifacts").glob("*/.tmp/*"))
    final_ok = res.returncode == 0 and same and ml == 0 and pf == 0 and not tmp
    for r in kill_rows:
        r.recovered = int(final_ok and not r.notes)
        r.silently_wrong = int(res.returncode == 0 and ok and not same)
    if not final_ok:
        kill_rows[-1].notes.append(
            f"rc={res.returncode} same={same} running={ml},{pf} tmp={tmp}: {res.stderr[-300:]}"
        )


# ------------------------------------------------------------------------- concurrency
def concurrency(data: Path, rows: list[Row]) -> None:
    """A run that reads ltv's tables while another process refreshes ltv."""
    row = Row("2 concurrent runs, one refreshing ltv while the other reads it", tried=1)
    rows.append(row)
    # a long ilc_study (300 batches): the refresh commits while the reader is inside it,
    # and the reader loads ltv's tables again afterwards, for pretrain
    reader = subprocess.Popen(
        [str(ILCIRL), "run", "--config", str(QUICK), *SMALL, "--set", "ilc.batches=300"],
        env=env_for(data),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert reader.stdout is not None
    lines = []
    for line in reader.stdout:
        lines.append(line)
        if re.search(r"ilc_study \[[0-9a-f]+\]: not in store, computing", line):
            break
    refresher = ilcirl(data, *run_args("--refresh", "ltv", "--until", "ltv"))
    rest = reader.communicate(timeout=TIMEOUT)[0]
    text = "".join(lines) + rest
    stamp = r"(\d\d:\d\d:\d\d[,.]\d+) .*"
    read = re.search(stamp + r"pretrain \[[0-9a-f]+\]: not in store", text)
    wrote = refresher and re.search(stamp + r"ltv \[[0-9a-f]+\]: computed in", refresher.stderr)
    if not (read and wrote and wrote[1] < read[1]):
        row.notes.append("the reader did not read ltv again after the refresh committed")
    if refresher is None:
        row.stuck = 1
        return
    both = reader.returncode == 0 and refresher.returncode == 0
    row.detected = int("Recomputed" in refresher.stdout)
    after = snapshot(data)
    if both and all(after[s]["status"] == "hit" for s in STAGES) and "Corrupt" not in text:
        row.recovered = 1
    else:
        row.notes.append(f"reader rc={reader.returncode}: {text[-600:]}")


def both_runs_tracked(data: Path, stages: tuple[str, ...]) -> bool:
    """Two pipeline runs in MLflow, both finished, each with one child run per stage."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{data}/mlflow.db")
    exp = client.get_experiment_by_name("ilcirl")
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'pipeline'")
    if [p.info.status for p in parents] != ["FINISHED", "FINISHED"]:
        return False
    for parent in parents:
        children = client.search_runs(
            [exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'"
        )
        if sorted(c.info.run_name for c in children) != sorted(stages):
            return False
    return True


def concurrent_cold_runs(data: Path, rows: list[Row]) -> None:
    """Two runs started together on a fresh data folder: one computes each stage, the other
    waits for it; both are tracked, each with its stages."""
    row2 = Row("2 concurrent cold runs on one fresh data folder", tried=1)
    rows.append(row2)
    fresh = data.parent / "concurrent-fresh"
    procs = [
        subprocess.Popen(
            [str(ILCIRL), *run_args("--until", "ltv")],
            env=env_for(fresh),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    stages = ("rto", "ltv")
    computed = [
        sum(
            1
            for o in outs
            for ln in o.splitlines()
            if f"{s} [" in ln and "not in store, computing" in ln
        )
        for s in stages
    ]
    row2.detected = int(computed == [1, 1])  # the second process waited for the first's lock
    st = store(fresh)
    stored = all(st.lookup(s, KEYS[s]).status == "hit" and len(st.keys(s)) == 1 for s in stages)
    ok = all(p.returncode == 0 for p in procs) and stored
    if ok and both_runs_tracked(fresh, stages):
        row2.recovered = 1
    else:
        row2.notes.append(f"rc={[p.returncode for p in procs]}: {outs[0][-300:]}")


# -------------------------------------------------------------------------- bad configs
def bad_configs(work: Path, rows: list[Row]) -> None:
    """Each must end in seconds, rc 2, one line naming the cause, nothing created."""
    files = work / "configs"
    files.mkdir()
    (files / "empty.yaml").write_text("")
    (files / "latin1.yaml").write_bytes(b"name: caf\xe9\n")
    (files / "a-folder").mkdir()
    cases: list[tuple[str, list[str], dict[str, str], str]] = [
        ("disturbance.v=.inf", ["--set", "disturbance.v=.inf"], {}, "'disturbance.v' = inf"),
        ("plant.lambda1=.nan", ["--set", "plant.lambda1=.nan"], {}, "'plant.lambda1' = nan"),
        ("ilc.batches=true", ["--set", "ilc.batches=true"], {}, "'ilc.batches' = True"),
        ("online.episodes=1e12", ["--set", "online.episodes=1.0e+12"], {}, "less than or equal"),
        ("malformed --set value", ["--set", "online.episodes=[1,"], {}, "not valid YAML"),
        ("--set without '='", ["--set", "online.episodes"], {}, "not of the form"),
        ("empty config file", ["--config", str(files / "empty.yaml")], {}, "is empty"),
        ("non-UTF-8 config file", ["--config", str(files / "latin1.yaml")], {}, "not UTF-8"),
        ("config path is a folder", ["--config", str(files / "a-folder")], {}, "is a directory"),
        ("config file missing", ["--config", str(files / "nope.yaml")], {}, "does not exist"),
        (
            "PREFECT_API_URL pointing at nothing",
            [],
            {"PREFECT_API_URL": "http://127.0.0.1:9/api"},
            "cannot be reached",
        ),
        (
            "MLFLOW_TRACKING_URI pointing at nothing",
            [],
            {"MLFLOW_TRACKING_URI": "http://127.0.0.1:9"},
            "cannot be reached",
        ),
        (
            "artifact root not writable",
            [],
            {"ILCIRL_ARTIFACT_ROOT": str(files / "empty.yaml" / "artifacts")},
            "is not writable",
        ),
    ]
    for name, args, extra, needle in cases:
        row = Row(f"bad input: {name}", tried=1)
        rows.append(row)
        data = work / f"bad-{len(rows)}"
        argv = ["run", *SMALL, *args] if "--config" in args else [*run_args(), *args]
        t0 = time.monotonic()
        res = ilcirl(data, *argv, env=env_for(data, **extra), timeout=120)
        if res is None:
            row.stuck = 1
            continue
        secs = time.monotonic() - t0
        err = res.stderr.strip().splitlines()
        last = err[-1] if err else ""
        row.detected = int(res.returncode == 2 and needle in last and "Traceback" not in res.stderr)
        nothing = not (data / "artifacts").exists() or not any((data / "artifacts").iterdir())
        if row.detected and nothing and secs < 30:
            row.recovered = 1
        else:
            row.notes.append(f"rc={res.returncode} {secs:.0f}s: {res.stderr[-300:]}")
        if res.returncode == 0:
            row.silently_wrong = 1


def release_pins() -> None:
    """Close this script's own reads of artifact generations (so a mount can go)."""
    from tasks._locks import unpin_all

    unpin_all()


def mounted(path: Path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    ok = (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True
        ).returncode
        == 0
    )
    return ok


def disk_faults(work: Path, rows: list[Row]) -> None:
    """A full disk during a stage's write, and a read-only artifact root (tmpfs mounts)."""
    full_row = Row("disk full while a stage writes", tried=0)
    ro_row = Row("read-only artifact root", tried=0)
    rows += [full_row, ro_row]
    full, ro = work / "full", work / "ro"
    if os.geteuid() != 0 or not mounted(full, "size=600k"):
        full_row.notes.append("not tried: mounting a tmpfs needs root")
        ro_row.notes.append("not tried: mounting a tmpfs needs root")
        return
    try:
        full_row.tried = 1
        data = work / "disk-full"
        res = ilcirl(data, *run_args(), env=env_for(data, ILCIRL_ARTIFACT_ROOT=str(full)))
        if res is None:
            full_row.stuck = 1
        else:
            said = "No space left on device; nothing was committed" in res.stderr
            full_row.detected = int(res.returncode != 0 and said)
            from tasks.store import ArtifactStore

            st = ArtifactStore(full)
            consistent = all(
                st.lookup(s, k).status in ("hit", "missing") for s, k in KEYS.items()
            ) and not list(full.glob("*/.tmp/*"))
            tracebacks = res.stderr.count("Traceback")
            full_row.recovered = int(full_row.detected and consistent and tracebacks == 0)
            if not full_row.recovered:
                full_row.notes.append(f"tracebacks={tracebacks} consistent={consistent}")
            full_row.silently_wrong = int(res.returncode == 0)
    finally:
        release_pins()
        subprocess.run(["umount", str(full)], check=False)
    if not mounted(ro, "size=1m,ro"):
        ro_row.notes.append("not tried: read-only mount failed")
        return
    try:
        ro_row.tried = 1
        data = work / "read-only"
        t0 = time.monotonic()
        res = ilcirl(data, *run_args(), env=env_for(data, ILCIRL_ARTIFACT_ROOT=str(ro / "a")))
        if res is None:
            ro_row.stuck = 1
        else:
            ro_row.detected = int(res.returncode == 2 and "is not writable" in res.stderr)
            ro_row.recovered = int(ro_row.detected and time.monotonic() - t0 < 15)
            ro_row.silently_wrong = int(res.returncode == 0)
    finally:
        release_pins()
        subprocess.run(["umount", str(ro)], check=False)


# -------------------------------------------------------------------------------- main
def table(rows: list[Row]) -> str:
    lines = [
        "| fault | tried | detected | recovered | silently wrong | stuck |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        note = f" ({r.notes[0][:60]})" if r.notes and not r.tried else ""
        lines.append(
            f"| {r.fault}{note} | {r.tried} | {r.detected} | {r.recovered} | "
            f"{r.silently_wrong} | {r.stuck} |"
        )
    t = [sum(getattr(r, a) for r in rows) for a in ("tried", "detected", "recovered")]
    sw, st = sum(r.silently_wrong for r in rows), sum(r.stuck for r in rows)
    lines.append(f"| **total** | {t[0]} | {t[1]} | {t[2]} | {sw} | {st} |")
    return "\n".join(lines)


class Reference:
    """The reference run's snapshot, set by one stream and awaited by the other."""

    def __init__(self) -> None:
        self._done = threading.Event()
        self._value: dict | None = None

    def set(self, value: dict | None) -> None:
        self._value = value
        self._done.set()

    def __call__(self) -> dict:
        self._done.wait()
        if self._value is None:
            raise SystemExit("the reference run failed (see above)")
        return self._value


def on_the_reference_folder(data: Path, parts: set[str], ref: Reference, rows: list[Row]) -> None:
    """The reference run, then the faults that start from its store."""
    log(f"reference run in {data}")
    value = None
    try:  # the other stream waits for the reference: it is set however this ends
        first = ilcirl(data, *run_args())
        if first is None or first.returncode != 0:
            tail = first.stderr[-3000:] if first else "stuck"
            raise SystemExit(f"the reference run failed:\n{tail}")
        value = snapshot(data)
    finally:
        ref.set(value)
    if "damage" in parts:
        damage_matrix(data, rows)
        mlflow_damage(data, rows)
    if "concurrency" in parts:
        concurrency(data, rows)


def on_folders_of_their_own(work: Path, parts: set[str], ref: Reference, rows: list[Row]) -> None:
    """The kill points and the two cold runs (fresh folders), the bad inputs (one folder
    each)."""
    if "kill" in parts:
        kill_matrix(work / "kills", ref, rows)
    if "concurrency" in parts:
        concurrent_cold_runs(work / "store", rows)
    if "config" in parts:
        bad_configs(work, rows)


def in_streams(jobs: int, streams: list[Callable[[list[Row]], None]]) -> list[Row]:
    """Run the streams (``jobs`` at a time, in threads: each waits on its subprocesses) and
    return their rows in stream order; an exception in any stream is raised here."""
    rows: list[list[Row]] = [[] for _ in streams]
    errors: list[BaseException] = []

    def one(i: int) -> None:
        try:
            streams[i](rows[i])
        except BaseException as err:  # re-raised in the caller's thread
            errors.append(err)

    for start in range(0, len(streams), jobs):
        threads = [  # daemons: a Ctrl-C (it reaches the runs too) ends the script
            threading.Thread(target=one, args=(i,), name=f"stream {i + 1}", daemon=True)
            for i in range(start, min(start + jobs, len(streams)))
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    if errors:
        raise errors[0]
    return [r for stream in rows for r in stream]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=None, help="where the data folders go")
    parser.add_argument(
        "--only", choices=["damage", "kill", "concurrency", "config", "disk"], action="append"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        choices=[1, 2],
        default=2,
        help="streams of faults at the same time (default 2; the table is the same)",
    )
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="ilcirl-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    parts = set(args.only or ["damage", "kill", "concurrency", "config", "disk"])
    KEYS.update(keys_of([a for a in SMALL if a != "--set"]))
    t0 = time.monotonic()
    ref = Reference()
    rows = in_streams(
        args.jobs,
        [
            lambda rows: on_the_reference_folder(work / "store", parts, ref, rows),
            lambda rows: on_folders_of_their_own(work, parts, ref, rows),
        ],
    )
    if "disk" in parts:
        disk_faults(work, rows)
    print(table(rows))
    print(
        f"\n{time.monotonic() - t0:.0f} s with --jobs {args.jobs}; "
        "command: .venv/bin/python benchmarks/fault_injection.py"
    )
    for r in rows:
        for note in r.notes:
            print(f"note: {r.fault}: {note}", file=sys.stderr)
    bad = sum(r.silently_wrong + r.stuck for r in rows)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
