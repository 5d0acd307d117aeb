"""ilcirl_core: the IL-CIRL method, pure (no Prefect, no MLflow, no file paths)."""

__version__ = "0.1.0"
