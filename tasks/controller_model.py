"""The deployable lean controller as an MLflow ``pyfunc`` model, registered per config.

The online stage's child run logs :class:`LeanControllerModel` (the numpy actor of the
stored agent, the informer's Kalman filter and the observation scaling,
:class:`ilcirl_core.deploy.LeanController`) under the artifact path ``controller`` and
registers it as ``ilcirl-<config name>``; the model version carries the online artifact's
key (tag ``artifact_key``), so a later run taken from the store registers nothing new.

Input of ``predict``: a DataFrame, one row per step, columns ``batch`` (int, any batch
label), ``step`` (int, 0, 1, … within each batch) and one float column per online
measurement, named as the plant's state (the reactor: ``T`` and ``T_J``, K). The
measurement in row ``step = t`` is ``z(t)``, taken before the input of step ``t`` is
chosen; at ``step = 0`` it is ignored (may be NaN). Output: the same rows (same index),
columns ``batch``, ``step`` and one float column per plant input (the reactor: ``F``,
L/s). Each batch starts from the stored filter state (the model's prior) and is run
causally step by step, so a partial batch (steps ``0..t``) returns the first ``t + 1``
inputs of the whole batch; batches of one request are independent (no batch-to-batch
learning: that needs the lab measurement, :meth:`ilcirl_core.deploy.LeanController.end_batch`).

Loading needs the ``ilcirl`` package installed (the pickled controller is made of its
classes); this module imports MLflow, so it is imported only when a model is logged or
loaded. The controller's own module (torch, SB3) is imported only to build a controller:
a run that finds its version registered does not pay for it.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

import mlflow.pyfunc
import numpy as np
import pandas as pd

from ilcirl_core.config import ExperimentConfig
from tasks.store import Manifest

if TYPE_CHECKING:
    from mlflow.models import ModelSignature

    from ilcirl_core.deploy import LeanController
    from tasks.tracking import Tracker

log = logging.getLogger("ilcirl.controller_model")

#: artifact path of the model in the online stage's child run
MODEL_ARTIFACT = "controller"
#: the agent the model is built from (the online stage's stored agent)
AGENT_BLOB = "agent.zip"
_REQUIREMENTS = ("numpy", "pandas", "scipy", "casadi", "torch", "stable-baselines3", "gymnasium")


def model_name(cfg: ExperimentConfig) -> str:
    """The registered model of a config: ``ilcirl-<config name>``."""
    return "ilcirl-" + re.sub(r"[^A-Za-z0-9_.-]+", "-", cfg.name)


class LeanControllerModel(mlflow.pyfunc.PythonModel):
    """``pyfunc`` wrapper of a :class:`ilcirl_core.deploy.LeanController` (module docstring).

    Parameters
    ----------
    controller
        The controller, at the start of a batch; pickled with the model.
    measured
        Names of the online measurements (input columns), in the filter's order.
    inputs
        Names of the plant inputs (output columns).
    """

    def __init__(self, controller: LeanController, measured: list[str], inputs: list[str]) -> None:
        self.controller = controller
        self.measured, self.inputs = list(measured), list(inputs)
        self.steps = int(controller.kf.N)

    def predict(
        self, context: Any, model_input: pd.DataFrame, params: dict[str, Any] | None = None
    ) -> pd.DataFrame:
        """The inputs, step by step, for each batch's measurement sequence.

        Raises
        ------
        ValueError
            For a missing column, steps of a batch that are not ``0, 1, …`` (in any row
            order), more steps than the batch has, or a missing measurement after step 0.
        """
        df = pd.DataFrame(model_input)
        missing = [c for c in ("batch", "step", *self.measured) if c not in df.columns]
        if missing:
            raise ValueError(f"input lacks the column(s) {missing}")
        out = np.full((len(df), len(self.inputs)), np.nan)
        position = pd.Series(np.arange(len(df)), index=df.index)
        for batch, rows in df.groupby("batch", sort=False):
            rows = rows.sort_values("step", kind="stable")
            steps = rows["step"].to_numpy()
            if not np.array_equal(steps, np.arange(len(steps))):
                raise ValueError(f"batch {batch}: steps must be 0, 1, …, got {steps.tolist()}")
            if len(steps) > self.steps:
                raise ValueError(f"batch {batch}: {len(steps)} steps, the batch has {self.steps}")
            z = rows[self.measured].to_numpy(dtype=float)
            if len(z) > 1 and not np.isfinite(z[1:]).all():
                raise ValueError(f"batch {batch}: a measurement after step 0 is missing")
            ctrl = self.controller
            ctrl.start_batch()  # the stored prior: predict never calls end_batch
            where = position.loc[rows.index].to_numpy()
            for t in range(len(steps)):
                out[where[t]] = ctrl.action(t, None if t == 0 else z[t])
        result = pd.DataFrame(out, columns=self.inputs, index=df.index)
        result.insert(0, "step", df["step"].astype("int64"))
        result.insert(0, "batch", df["batch"].astype("int64"))
        return result


def build_controller(
    cfg: ExperimentConfig,
    rto: Mapping[str, pd.DataFrame],
    ltv: Mapping[str, pd.DataFrame],
    agent: bytes,
) -> tuple[LeanController, list[str], list[str]]:
    """The lean controller of a stored agent, and its measurement and input names.

    Raises
    ------
    ValueError
        For ``ilc.mode = "b2b"`` (no within-batch filter to act on).
    """
    from ilcirl_core import stages
    from ilcirl_core.deploy import LeanController  # torch and SB3: only to build one
    from ilcirl_core.rl.agent_io import load_agent

    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, dict(rto), dict(ltv))
    ctrl = LeanController.from_model(load_agent(agent), model, plant, cfg)
    measured = [plant.state_names[i] for i in plant.online_outputs]
    return ctrl, measured, list(plant.input_names)


def signature(measured: list[str], inputs: list[str]) -> ModelSignature:
    """The signature: batch, step and the measurements in; batch, step and the inputs out."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, Schema

    keys = [ColSpec("long", "batch"), ColSpec("long", "step")]
    return ModelSignature(
        inputs=Schema([*keys, *(ColSpec("double", m) for m in measured)]),
        outputs=Schema([*keys, *(ColSpec("double", u) for u in inputs)]),
    )


def nominal_example(ctrl: LeanController, measured: list[str]) -> pd.DataFrame:
    """An input example: one batch measuring exactly the nominal trajectory (no noise)."""
    kf = ctrl.kf
    z = kf.model.x_nom[: kf.N][:, list(kf.plant.online_outputs)]
    df = pd.DataFrame(z, columns=measured)
    df.insert(0, "step", np.arange(kf.N, dtype="int64"))
    df.insert(0, "batch", np.zeros(kf.N, dtype="int64"))
    return df


def _requirements() -> list[str]:
    out = []
    for lib in _REQUIREMENTS:
        try:
            out.append(f"{lib}=={version(lib)}")
        except PackageNotFoundError:
            continue
    return out


def registered_version(tracker: Tracker, name: str, key: str) -> str | None:
    """The version of model ``name`` built from online artifact ``key``, if registered."""
    from mlflow.exceptions import MlflowException

    try:
        versions = tracker.client.search_model_versions(f"name = '{name}'")
    except MlflowException:
        return None
    for v in versions:
        if v.tags.get("artifact_key") == key:
            return str(v.version)
    return None


def log_controller(
    tracker: Tracker,
    run_id: str,
    manifest: Manifest,
    cfg: ExperimentConfig,
    upstream: Mapping[str, Manifest],
) -> str | None:
    """Log and register the lean controller of the online stage's artifact (a stage ``track``).

    Logged under ``controller`` in the stage's run ``run_id`` (signature, input example,
    pinned requirements) and registered as :func:`model_name`; the version gets the tags
    ``artifact_key`` and ``config_hash``. Nothing is logged when a version of this
    artifact key is already registered (a store hit), nor for ``ilc.mode = "b2b"``.
    The run gets the tag ``registered_model`` (``<name>/<version>``).

    Returns
    -------
    str or None
        The model version, or None if there is no lean controller for this config.
    """
    from mlflow.models import Model

    from tasks._stage import default_store
    from tasks.mlflow_logging import fluent_uri

    name, key = model_name(cfg), manifest["key"]
    if cfg.ilc.mode == "b2b":
        log.info("online: no lean controller for ilc.mode 'b2b'; no model registered")
        return None
    known = registered_version(tracker, name, key)
    if known is None:
        store = default_store()
        ctrl, measured, inputs = build_controller(
            cfg,
            store.load_tables(upstream["rto"]),
            store.load_tables(upstream["ltv"]),
            store.load_blob(manifest, AGENT_BLOB),
        )
        with fluent_uri(tracker.uri, tracker.experiment_id()):
            info = Model.log(
                artifact_path=None,
                name=MODEL_ARTIFACT,
                flavor=mlflow.pyfunc,
                run_id=run_id,
                python_model=LeanControllerModel(ctrl, measured, inputs),
                signature=signature(measured, inputs),
                input_example=nominal_example(ctrl, measured),
                pip_requirements=_requirements(),
                registered_model_name=name,
                await_registration_for=0,
            )
        known = str(info.registered_model_version)
        tracker.client.set_model_version_tag(name, known, "artifact_key", key)
        tracker.client.set_model_version_tag(name, known, "config_hash", cfg.config_hash())
        log.info("online: lean controller registered as %s version %s", name, known)
    tracker.client.set_tag(run_id, "registered_model", f"{name}/{known}")
    return known
