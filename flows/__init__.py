"""Prefect flows of the pipeline (wiring only) and the ``ilcirl`` command line."""

from tasks.settings import apply_prefect_env

apply_prefect_env()
