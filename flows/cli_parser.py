"""The ``ilcirl`` argument parser: one sub-parser per command, stage choices from the registry."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from flows.registry import EXPLORATION, PIPELINE, STAGES

DEFAULT_CONFIG = "configs/quick.yaml"
DEFAULT_CRON = "0 2 * * *"


class UsageError(ValueError):
    """A command-line argument is invalid."""


class _Once(argparse.Action):
    """An option that takes one value: given twice, a usage error instead of the last one
    silently winning (``--only rto --only ltv`` would otherwise run ``ltv`` alone)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        before = getattr(namespace, self.dest, None)
        if before is not None:
            parser.error(f"{option_string} given twice ({before}, {values}): give it once")
        setattr(namespace, self.dest, values)


def _add_overrides(p: argparse.ArgumentParser, help_text: str) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help=help_text,
    )


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default=DEFAULT_CONFIG,
        help=f"YAML experiment config, relative to the cwd or the repo (default {DEFAULT_CONFIG})",
    )
    _add_overrides(p, "override one config value, e.g. --set ilc.batches=20 (repeatable)")


def _add_run_commands(sub: Any) -> None:
    p = sub.add_parser(
        "run",
        help="run the pipeline (stages in the store are read, not recomputed)",
        description="Run the pipeline through Prefect; each stage's artifact is stored under "
        "the hash of the config fields it reads, its code version and its upstream keys, and "
        "logged to MLflow. The plan (stages from the store, stages to compute, estimated "
        "time) is printed first. Stages that do not depend on each other compute side by "
        "side in ILCIRL_WORKERS processes (default: the cores). Without PREFECT_API_URL a "
        "temporary local Prefect server is used, except when every stage is in the store: "
        "such a run is recorded in MLflow only.",
    )
    _add_config_args(p)
    p.add_argument(
        "--only",
        choices=PIPELINE,
        action=_Once,
        help="run only this stage (upstream must be stored)",
    )
    p.add_argument(
        "--refresh",
        choices=PIPELINE,
        action=_Once,
        help="recompute this stage and the stages that depend on it",
    )
    p.add_argument("--until", choices=PIPELINE, action=_Once, help="stop after this stage")

    p = sub.add_parser(
        "status",
        help="show what is stored for a config, stage by stage",
        description="For each stage: its key for this config, whether a verified artifact "
        "exists, and for a stage still to compute, its estimated time; then what a run "
        "would take, as its plan says. Computes nothing.",
    )
    _add_config_args(p)

    p = sub.add_parser(
        "explore",
        help="exploration study: online training for each exploration.log_stds value",
        description="Run rto, ltv and pretrain (from the store as in the pipeline), then "
        "stage 5 once per value of exploration.log_stds (the policy's initial log-std after "
        "pretraining), reporting training-time and deterministic agent-alone errors for each.",
    )
    _add_config_args(p)
    p.add_argument(
        "--refresh",
        choices=EXPLORATION,
        action=_Once,
        help="recompute this stage and the stages that depend on it",
    )


def _add_service_commands(sub: Any) -> None:
    p = sub.add_parser(
        "serve",
        help="serve the pipeline as a Prefect deployment on a cron schedule",
        description="Register the pipeline as a Prefect deployment with a cron schedule and "
        "keep serving it (Ctrl-C stops). Needs a real Prefect server: run `prefect server "
        "start` in another terminal and set PREFECT_API_URL=http://127.0.0.1:4200/api; the "
        "temporary server of `ilcirl run` cannot schedule.",
    )
    _add_config_args(p)
    p.add_argument(
        "--cron", default=DEFAULT_CRON, help=f"cron schedule, UTC (default {DEFAULT_CRON!r})"
    )
    p.add_argument("--name", default="scheduled", help="deployment name (default 'scheduled')")
    p.add_argument("--timezone", default=None, help="IANA timezone of the cron (default UTC)")

    p = sub.add_parser(
        "ui",
        help="open MLflow's UI on the embedded tracking store (127.0.0.1)",
        description="Run `mlflow ui` on the project's SQLite store and artifact folder, bound "
        "to 127.0.0.1, and print the address of the ilcirl experiment's runs table. With "
        "MLFLOW_TRACKING_URI pointing at a server, print that address instead.",
    )
    p.add_argument("--port", type=int, default=5000, help="port (default 5000)")
    p.add_argument("--open", action="store_true", help="also open the address in a browser")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="uvicorn workers of the server (default 1: one person browsing)",
    )

    p = sub.add_parser(
        "report",
        help="write the HTML report of a pipeline run from its stored artifacts",
        description="Regenerate the self-contained HTML report of a pipeline run (its MLflow "
        "parent run id, or a unique prefix, as printed by `ilcirl run`) or of a config file, "
        "from the artifact store only: nothing is recomputed.",
    )
    p.add_argument(
        "run", nargs="?", help="MLflow pipeline run id (or prefix), or a config YAML path"
    )
    p.add_argument(
        "--config",
        default=None,
        help="a config YAML path, as the other commands take it (instead of RUN)",
    )
    _add_overrides(p, "overrides when RUN is a config")
    p.add_argument(
        "--out",
        default=None,
        help="output file, or a folder to write it into: an existing one, or a path ending "
        "in / (default: the data folder's reports/)",
    )


def _add_diff_command(sub: Any) -> None:
    p = sub.add_parser(
        "diff",
        help="compare the stored artifacts with another store's, key by key",
        description="For every stage key both stores hold, say whether the artifacts are "
        "identical, the same but for wall-clock times, or different (and what differs: "
        "files, table columns with their largest difference, metrics). Keys only one store "
        "holds are listed. Exits with 1 if a shared key differs, is damaged in either store, "
        "or none is shared. Use it to check that another commit, machine or worker count "
        "reproduces a run.",
    )
    p.add_argument(
        "other",
        help="the other store: a data folder (its artifacts/ is read), an artifact folder, "
        "or an s3:// store URL",
    )
    p.add_argument(
        "--stage",
        dest="stages",
        action="append",
        choices=STAGES,
        help="compare only this stage (repeatable; default: every stage)",
    )


def _add_sweep_command(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="run the pipeline over seeds x scenarios on a Dask cluster",
        description="Run every (scenario, seed) branch through Prefect on a Dask task runner "
        "(a local cluster, or an existing scheduler with --address). Shared stages (rto, ltv) "
        "are computed once. Writes data/sweeps/<key>/ (summary.parquet/.md: median, IQR, min, "
        "max over seeds; figures) and logs a parent MLflow run.",
    )
    _add_config_args(p)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="seeds (default 0 1)")
    p.add_argument(
        "--scenarios",
        nargs="+",
        default=["paper"],
        help="named scenarios of the config's plant (default paper; an unknown name is "
        "refused with the list of known ones)",
    )
    p.add_argument("--workers", type=int, default=2, help="local Dask workers (default 2)")
    p.add_argument("--address", default=None, help="existing Dask scheduler, tcp://host:port")
    p.add_argument("--no-track", action="store_true", help="do not log to MLflow")


class _Version(argparse.Action):
    """``--version``: the installed package's version and the checkout's commit, found only
    when asked (every other command starts without them)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *args: Any, **kwargs: Any) -> None:
        from importlib.metadata import PackageNotFoundError, version

        from tasks.tracking import git_commit

        try:
            text = f"ilcirl {version('ilcirl')}"
        except PackageNotFoundError:
            text = "ilcirl (not installed)"
        print(f"{text}, commit {git_commit(Path(__file__).resolve().parents[1])}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The ``ilcirl`` argument parser (one sub-parser per command)."""
    parser = argparse.ArgumentParser(
        prog="ilcirl",
        description="IL-CIRL batch-process-control study as a cached Prefect pipeline.",
        epilog="State lives under the repository's data/ folder (ILCIRL_DATA_DIR moves it).",
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run_commands(sub)
    _add_service_commands(sub)
    _add_sweep_command(sub)
    _add_diff_command(sub)
    return parser
