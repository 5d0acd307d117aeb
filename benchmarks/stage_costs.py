"""Measure each stage's cost per work unit: the defaults of the run plan's time estimates.

Before a stage has an artifact in the store, ``ilcirl run`` estimates its time as its work
(simulated plant steps, for the RL stages) times the default cost per unit in
``tasks/stage_costs.json``; afterwards it uses the costs measured on that machine's own
artifacts. This script runs ``ilcirl run`` on an empty store (a temporary data folder of
its own, stages side by side as a user runs them), or reads a given data folder's store
with ``--data`` (the store of that data folder, whatever ``ILCIRL_*`` says), and prints
for each stage its compute seconds, work units and cost per unit next to the current
default (with ``--data``, the store should hold runs of one config: the medians mix
whatever it holds). ``--write`` stores the measured costs (the median over
the store's artifacts of each stage) as the new defaults, with the machine's reference
workload (``bench_pipeline.py``'s), the commit and the date. The exploration stage's work
is stage 5's steps once per log-std, so it gets stage 5's cost.

Run: ``.venv/bin/python benchmarks/stage_costs.py [--config configs/paper.yaml]
[--data DIR] [--write]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_pipeline import ILCIRL, REPO, reference_seconds, timed

COSTS = REPO / "tasks" / "stage_costs.json"
#: stages whose work is another stage's, unit for unit
SAME_WORK = {"exploration": "online"}


def measured_costs(data: Path) -> dict[str, tuple[float, float, float]]:
    """Per stage in ``data``'s artifact store: median compute seconds, median work units and
    the median cost per unit over its artifacts."""
    from flows.registry import PIPELINE
    from tasks.store import ArtifactStore

    store = ArtifactStore(data / "artifacts")  # this folder's store, whatever is configured
    rows = {}
    for stage in (*PIPELINE, *SAME_WORK):
        found = [(m.get("compute_seconds"), m.get("work_units")) for m in store.history(stage)]
        pairs = [(secs, units) for secs, units in found if secs is not None and units]
        if pairs:
            secs, units = zip(*pairs, strict=True)
            rate = statistics.median(s / u for s, u in pairs)
            rows[stage] = (statistics.median(secs), statistics.median(units), rate)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--config",
        default="configs/paper.yaml",
        help="the config of the cold run (default configs/paper.yaml, about 3-4 min on 2 "
        "slow cores); not used with --data",
    )
    ap.add_argument(
        "--data", type=Path, help="read this data folder's store (ILCIRL_DATA_DIR) instead"
    )
    ap.add_argument(
        "--write", action="store_true", help=f"store the measured costs in tasks/{COSTS.name}"
    )
    args = ap.parse_args()
    if args.data is not None:
        args.data = args.data.expanduser().resolve()
        if not (args.data / "artifacts").is_dir():
            ap.error(f"--data {args.data}: no artifact store in it (no artifacts/ folder)")
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    ref = reference_seconds()
    print(f"reference workload before: {ref:.2f} s")
    with tempfile.TemporaryDirectory(prefix="ilcirl-stage-costs-") as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "data"
            config = str((REPO / args.config).resolve())
            wall = timed([str(ILCIRL), "run", "--config", config], data)
            print(f"ilcirl run --config {args.config} on an empty store: {wall:.1f} s")
        rows = measured_costs(data)
    old = json.loads(COSTS.read_text())["seconds_per_unit"]
    print(f"{'stage':12s} {'compute s':>10s} {'units':>9s} {'s/unit':>10s} {'default':>10s}")
    for stage, (secs, units, rate) in rows.items():
        was = old.get(stage, float("nan"))
        print(f"{stage:12s} {secs:10.2f} {units:9.0f} {rate:10.3e} {was:10.3e}")
    print(f"reference workload after: {reference_seconds():.2f} s")
    if not rows:
        sys.exit("no stage artifact with a cost in the store: nothing measured")
    if args.write:
        costs = {stage: float(f"{rate:.3g}") for stage, (_, _, rate) in rows.items()}
        costs |= {s: costs[o] for s, o in SAME_WORK.items() if o in costs and s not in costs}
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
        doc = {
            "measured": {
                "by": "benchmarks/stage_costs.py",
                "config": args.config if args.data is None else str(args.data),
                "commit": commit,
                "date": datetime.date.today().isoformat(),
                "reference_workload_s": round(ref, 2),
            },
            "seconds_per_unit": {**old, **costs},
        }
        part = COSTS.with_name(f"{COSTS.name}.{os.getpid()}.part")
        part.write_text(json.dumps(doc, indent=2) + "\n")
        os.replace(part, COSTS)  # never a half-written file
        print(f"wrote {COSTS.relative_to(REPO)}")


if __name__ == "__main__":
    main()
