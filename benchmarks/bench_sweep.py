"""Does the sweep scale with Dask workers? The same small grid on 1 and 2 workers.

The benchmark works in a data folder of its own (``ILCIRL_DATA_DIR`` in a temporary
folder: a Prefect database holding only its own runs, its sweep summaries not in the
repository's ``data/``), whose Prefect database is created before the first timed run;
each run uses a fresh, empty artifact store (so every stage computes) and no MLflow.
The default grid is the quick config with fewer episodes (``SMALL``: each stage takes
about a second, so the fixed costs of a sweep weigh most); ``--grid quick`` runs the quick
config as it is.

The host's speed drifts by ±20 % from one run to the next, so ``--repeat N`` runs N pairs
(alternating which run of a pair goes first) and prints both the ratio of the medians and
the median of the pairs' ratios.

Run: ``.venv/bin/python benchmarks/bench_sweep.py [--grid small|quick] [--repeat N]
[--seeds 0 1] [--scenarios paper stationary]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

SMALL = ("ilc.batches=6", "pretrain.episodes=4", "pretrain.bc_batches=4", "online.episodes=8")
GRIDS: dict[str, tuple[str, ...]] = {"small": SMALL, "quick": ()}


def timed_sweep(
    workers: int, seeds: list[int], scenarios: list[str], overrides: tuple[str, ...] = SMALL
) -> float:
    """Wall time of one sweep with ``workers`` Dask workers on an empty store."""
    from flows.sweep import run_sweep

    with tempfile.TemporaryDirectory(prefix="ilcirl-bench-") as tmp:
        os.environ["ILCIRL_ARTIFACT_ROOT"] = str(Path(tmp) / "artifacts")
        t0 = time.perf_counter()
        run_sweep(
            str(Path(__file__).resolve().parents[1] / "configs" / "quick.yaml"),
            scenarios,
            seeds,
            overrides=overrides,
            workers=workers,
            track=False,
        )
        return time.perf_counter() - t0


def prepare_data_folder() -> Path:
    """A temporary data folder for the whole benchmark, with its Prefect database made
    (migrated or copied) by one untimed start of the temporary server."""
    data = Path(tempfile.mkdtemp(prefix="ilcirl-bench-data-"))
    os.environ["ILCIRL_DATA_DIR"] = str(data)  # before anything imports Prefect
    from tasks.prefect_server import prefect_api

    with prefect_api():
        pass
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--scenarios", nargs="+", default=["paper", "stationary"])
    ap.add_argument("--grid", choices=sorted(GRIDS), default="small")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="pairs of runs (1 worker and 2; every other pair starts with 2), medians printed",
    )
    args = ap.parse_args()
    print(f"data folder: {prepare_data_folder()}")
    runs: dict[int, list[float]] = {1: [], 2: []}
    for i in range(args.repeat):
        for workers in (1, 2) if i % 2 == 0 else (2, 1):  # a drifting host hits both alike
            runs[workers].append(timed_sweep(workers, args.seeds, args.scenarios, GRIDS[args.grid]))
        t1, t2 = runs[1][-1], runs[2][-1]
        print(f"pair {i + 1}: {t1:.1f} s / {t2:.1f} s = {t1 / t2:.2f}x", flush=True)
    t1, t2 = (statistics.median(runs[w]) for w in (1, 2))
    pairs = statistics.median(a / b for a, b in zip(runs[1], runs[2], strict=True))
    n = len(args.seeds) * len(args.scenarios)
    print(f"grid {args.grid!r} {GRIDS[args.grid]}: {len(args.scenarios)} scenarios x ", end="")
    print(f"{len(args.seeds)} seeds = {n} branches, median of {args.repeat}")
    print(f"1 worker : {t1:7.1f} s")
    print(f"2 workers: {t2:7.1f} s")
    print(f"speed-up : {t1 / t2:7.2f}x (medians); {pairs:.2f}x (median of the pairs' ratios)")


if __name__ == "__main__":
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    main()
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")
