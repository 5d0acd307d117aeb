"""Prefect tasks of the pipeline: one module per stage, plus the shared stage machinery.

Importing this package points Prefect at the project's state folders first
(:func:`tasks.settings.apply_prefect_env`), before any module here imports Prefect.
"""

from tasks.settings import apply_prefect_env

apply_prefect_env()
