"""How long ``ilcirl run`` takes, cold and warm, against the obvious alternatives.

All runs use one fresh data folder of their own (artifact store, MLflow and Prefect
databases) and the installed ``ilcirl`` script, as a user runs it:

1. the first run in the fresh folder (side by side; it also creates the databases);
2. warm: the same run again, every stage in the store (recorded without Prefect);
3. warm through a Prefect flow on a temporary server, the way every run went before;
4. cold: the artifact store emptied, stages side by side (``ILCIRL_WORKERS`` default);
5. cold: the artifact store emptied, one stage after the other (``ILCIRL_WORKERS=1``).

The machine's load and a fixed single-process reference (a pure-Python and numpy loop,
timed before and after) are printed, since a shared machine can be 20 % slower from one
quarter-hour to the next. Run:
``.venv/bin/python benchmarks/bench_pipeline.py [--config configs/paper.yaml]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ILCIRL = Path(sys.executable).with_name("ilcirl")

#: a warm run as a Prefect flow on a temporary server (what ``ilcirl run`` did for every run)
FLOW_RUN = """
import sys
from flows.pipeline import pipeline
from tasks.prefect_server import prefect_api
with prefect_api():
    pipeline(config_path=sys.argv[1])
"""


def reference_seconds() -> float:
    """A fixed single-process workload (Python loop and small numpy products), seconds."""
    import numpy as np

    a = np.random.default_rng(0).normal(size=(160, 160))
    t0 = time.perf_counter()
    acc = 0.0
    for i in range(300_000):
        acc += i % 7
    for _ in range(2_000):
        a = np.tanh(a @ a * 1e-3)
    return time.perf_counter() - t0


def timed(cmd: list[str], data: Path, **env: str) -> float:
    """Wall time of ``cmd`` on the data folder ``data`` (fails loudly on a non-zero exit)."""
    run_env = {
        k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "PREFECT_", "MLFLOW_"))
    }
    run_env |= {"ILCIRL_DATA_DIR": str(data), **env}
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=run_env, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.yaml")
    ap.add_argument("--skip-sequential", action="store_true", help="leave out run 5")
    args = ap.parse_args()
    config = str((REPO / args.config).resolve())
    run = [str(ILCIRL), "run", "--config", config]
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    print(f"reference workload before: {reference_seconds():.2f} s")
    rows = []
    with tempfile.TemporaryDirectory(prefix="ilcirl-bench-pipeline-") as tmp:
        data = Path(tmp) / "data"
        rows.append(("first run, fresh data folder (side by side)", timed(run, data)))
        rows.append(("warm, recorded without Prefect", timed(run, data)))
        flow = [sys.executable, "-c", FLOW_RUN, config]
        rows.append(("warm, as a Prefect flow (temporary server)", timed(flow, data)))
        shutil.rmtree(data / "artifacts")
        rows.append(("cold, empty artifact store, side by side", timed(run, data)))
        if not args.skip_sequential:
            shutil.rmtree(data / "artifacts")
            one = timed(run, data, ILCIRL_WORKERS="1")
            rows.append(("cold, empty artifact store, one after the other", one))
    print(f"config {args.config}")
    for what, wall in rows:
        print(f"  {what:<52}{wall:8.1f} s")
    by = dict(rows)
    warm, flow_warm = (
        by["warm, recorded without Prefect"],
        by["warm, as a Prefect flow (temporary server)"],
    )
    print(f"  warm: {flow_warm / warm:.1f}x faster than as a flow")
    if not args.skip_sequential:
        side = by["cold, empty artifact store, side by side"]
        one = by["cold, empty artifact store, one after the other"]
        print(f"  cold: side by side {one / side:.2f}x faster than one after the other")
    print(f"reference workload after: {reference_seconds():.2f} s")
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
