"""How long the temporary Prefect server takes to start: migrating a fresh database against
copying this machine's migrated empty one.

Each start is a fresh Python process entering ``tasks.prefect_server.prefect_api()`` (the
time to the point where a flow could begin: the server's boot and the reaping of dead
runs), on a data folder and a cache folder of the benchmark's own:

1. a fresh data folder, an empty cache: Prefect migrates (and the template is kept);
2. another fresh data folder: its database is a copy of that template;
3. the second folder again: its database exists.

Run: ``.venv/bin/python benchmarks/bench_prefect_start.py [--repeat N]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
START = """
import time
from tasks.prefect_server import prefect_api
t1 = time.perf_counter()
with prefect_api():
    print(f"{time.perf_counter() - t1:.3f}")
"""


def timed_start(data: Path, cache: Path) -> float:
    """Seconds to a usable temporary Prefect API on ``data`` (a process of its own)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ILCIRL_", "PREFECT_"))}
    env |= {"ILCIRL_DATA_DIR": str(data), "ILCIRL_CACHE_DIR": str(cache)}
    out = subprocess.run(
        [sys.executable, "-c", START], env=env, cwd=REPO, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="rounds of the three starts")
    args = ap.parse_args()
    rows: dict[str, list[float]] = {"migrated": [], "copied": [], "existing": []}
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory(prefix="ilcirl-bench-prefect-") as tmp:
            cache = Path(tmp) / "cache"
            rows["migrated"].append(timed_start(Path(tmp) / "one", cache))
            rows["copied"].append(timed_start(Path(tmp) / "two", cache))
            rows["existing"].append(timed_start(Path(tmp) / "two", cache))
    med = {k: statistics.median(v) for k, v in rows.items()}
    for name, what in (
        ("migrated", "fresh data folder, empty cache (migrates)"),
        ("copied", "fresh data folder, template in the cache"),
        ("existing", "existing database"),
    ):
        runs = ", ".join(f"{t:.1f}" for t in rows[name])
        print(f"{what:45s} {med[name]:6.1f} s  (runs: {runs})")
    print(f"copy instead of migration: {med['migrated'] / med['copied']:.1f}x faster")


if __name__ == "__main__":
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    main()
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")
