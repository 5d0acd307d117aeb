"""A plant of the user's own, in a module outside the package (``docs/examples/heated_tank.py``).

The plant modules are imported when the config models are built, once per process, so every
test that loads one runs a fresh interpreter.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ilcirl_core import plant_registry
from ilcirl_core.plants.batch_reactor import BatchReactorConfig, make_batch_reactor
from tests.cli_runs import ILCIRL, run_cli
from tests.conftest import QUICK, REPO

EXAMPLES = REPO / "docs" / "examples"
TANK = EXAMPLES / "heated_tank.yaml"
SHIPPED = sorted((REPO / "configs").glob("*.yaml"))

#: prints the registered kinds, the plugin modules, the shipped configs' hashes and the
#: tank config's plant model (if its kind is known)
PROBE = """
import json, sys
from ilcirl_core.config import ConfigError, load_config
from ilcirl_core.plant_registry import plant_kinds, plugin_modules
out = {"kinds": plant_kinds(), "modules": plugin_modules(), "hashes": {}}
for path in sys.argv[1:-1]:
    out["hashes"][path] = load_config(path).config_hash()
try:
    out["tank"] = type(load_config(sys.argv[-1]).plant).__name__
except ConfigError as err:
    out["tank"] = str(err)
print(json.dumps(out))
"""


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("ILCIRL_PLANT_MODULES", "PYTHONPATH")}
    return {**env, **extra}


def _ilcirl(command: str, config: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    """``ilcirl COMMAND --config CONFIG`` in a process of its own, its output captured."""
    return subprocess.run(
        [str(ILCIRL), command, "--config", str(config)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _probe(env: dict[str, str]) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", PROBE, *map(str, SHIPPED), str(TANK)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.splitlines()[-1])


def test_a_module_named_in_the_variable_adds_its_kind_and_changes_no_shipped_config() -> None:
    plain = _probe(_env())
    with_tank = _probe(_env(PYTHONPATH=str(EXAMPLES), ILCIRL_PLANT_MODULES="heated_tank"))
    assert "heated_tank" not in plain["kinds"]
    assert "not a kind" in plain["tank"] and "ILCIRL_PLANT_MODULES" in plain["tank"]
    assert set(with_tank["kinds"]) == {*plain["kinds"], "heated_tank"}
    assert with_tank["tank"] == "HeatedTankConfig"
    assert with_tank["modules"] == [["heated_tank", "ILCIRL_PLANT_MODULES"]]
    # the union of the plants' models is built from the registry: the same keys as before
    assert with_tank["hashes"] == plain["hashes"] and len(plain["hashes"]) == len(SHIPPED)


def test_an_installed_packages_entry_point_adds_its_kind(tmp_path: Path) -> None:
    dist = tmp_path / "heated_tank_plugin-1.0.dist-info"  # what pip install leaves
    dist.mkdir()
    (dist / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: heated-tank-plugin\nVersion: 1.0\n"
    )
    (dist / "entry_points.txt").write_text("[ilcirl.plants]\nheated_tank = heated_tank\n")
    got = _probe(_env(PYTHONPATH=f"{tmp_path}{os.pathsep}{EXAMPLES}"))
    assert "heated_tank" in got["kinds"] and got["tank"] == "HeatedTankConfig"
    assert got["modules"] == [["heated_tank", "entry point 'heated_tank' of group 'ilcirl.plants'"]]


BROKEN = {
    "missing": ("nosuch_plant", None, "No module named 'nosuch_plant' (is its folder on"),
    "silent": ("silent_plant", "x = 1\n", "registered no plant: it must call"),
    "a path": ("plants/my_plant.py", None, "(give the module's name, e.g. 'heated_tank' for"),
    "raising": ("raising_plant", "raise RuntimeError('bad constant')\n", "RuntimeError: bad"),
    "clash": (
        "clash_plant",
        "from ilcirl_core.plant_registry import PlantConfig, register_plant\n"
        "from typing import Literal\n"
        "class Reactor(PlantConfig):\n"
        "    kind: Literal['batch_reactor'] = 'batch_reactor'\n"
        "register_plant('batch_reactor', Reactor, print)\n",
        "'batch_reactor' is registered already, by ilcirl_core.plants.batch_reactor",
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_plant_module_that_does_not_load_stops_a_run_in_one_line(
    case: str, tmp_path: Path
) -> None:
    module, source, needle = BROKEN[case]
    if source is not None:
        (tmp_path / f"{module}.py").write_text(source)
    data = tmp_path / "data"
    env = _env(PYTHONPATH=str(tmp_path), ILCIRL_PLANT_MODULES=module, ILCIRL_DATA_DIR=str(data))
    res = _ilcirl("run", QUICK, env)
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode == 2, res.stderr[-2000:]
    assert last.startswith(f"ilcirl run: plant module '{module}' (ILCIRL_PLANT_MODULES)"), last
    assert needle in last and "Traceback" not in res.stderr
    assert not (data / "artifacts").exists()


def test_register_plant_refuses_a_kind_its_model_does_not_declare_or_another_model_holds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(plant_registry, "_PLANTS", dict(plant_registry._PLANTS))
    with pytest.raises(ValueError, match=r"must declare kind: Literal\['tank'\] = 'tank'"):
        plant_registry.register_plant("tank", BatchReactorConfig, make_batch_reactor)

    class Other(BatchReactorConfig):
        pass

    with pytest.raises(ValueError, match=r"registered already, by ilcirl_core\.plants\.batch_r"):
        plant_registry.register_plant("batch_reactor", Other, make_batch_reactor)
    # the same model again (a module imported twice) is no clash
    plant_registry.register_plant("batch_reactor", BatchReactorConfig, make_batch_reactor)


@pytest.mark.slow
def test_the_whole_pipeline_runs_on_the_example_plant_in_stage_processes(tmp_path: Path) -> None:
    data = tmp_path / "data"
    env = _env(
        PYTHONPATH=str(EXAMPLES),
        ILCIRL_PLANT_MODULES="heated_tank",
        ILCIRL_DATA_DIR=str(data),
        ILCIRL_WORKERS="2",  # the spawned stage processes load the plant module too
    )
    ran = run_cli(["run", "--config", str(TANK)], env, cwd=tmp_path)
    assert ran.returncode == 0, ran.output[-3000:]
    assert "computing in a stage process" in ran.output
    from tasks.store import ArtifactStore

    store = ArtifactStore(data / "artifacts")
    manifests = {}
    for stage in ("rto", "ltv", "ilc_study", "pretrain", "online", "baseline", "compare"):
        (key,) = store.keys(stage)
        found = store.lookup(stage, key)
        assert found.status == "hit", stage
        manifests[stage] = found.manifest
    m = manifests["ilc_study"]["metrics"]
    # the informer learns the colder hall: tracking far better than the open loop, no bound
    # crossed, and the batch ends near its setpoint where the open loop falls short
    assert m["hierarchical/mse_tracked_last4"] < 0.2 * m["open_loop/mse_tracked_last4"]
    assert m["hierarchical/violations_last4"] == 0
    assert abs(m["hierarchical/product_final_last4"] - 333.0) < 0.5
    assert m["open_loop/product_final_last4"] < 332.0
    figures = manifests["ilc_study"]["figures"]
    assert {"ilc_T_3d", "ilc_Q_3d"} <= set(figures)  # the plant's own states and input
    comparison = store.load_tables(manifests["compare"])["episodes"]
    assert set(comparison["method"]) == {"ilcirl", "ppo", "informer"}


# ---------------------------------------------------------------- what only a built plant knows
def _reactor():
    return make_batch_reactor(BatchReactorConfig())


def _h(n_rows: int, n_x: int = 4):
    import casadi as ca

    x = ca.SX.sym("x", n_x)
    return ca.Function("h", [x], [ca.vertcat(*[x[i] for i in range(n_rows)])])


def _path(**change):
    import numpy as np

    from ilcirl_core.plant import PathConstraints

    fields = dict(h=_h(2), lb=np.zeros(2), ub=np.ones(2), names=("C_A", "C_B"))
    return PathConstraints(**{**fields, **change})


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"names": ("C_A",)}, "h has 2 rows but 1 names ('C_A',)"),
        ({"lb": [0.0]}, "lb has shape (1,), expected (2,), one value per row of h"),
        ({"ub": [1.0, 1.0, 1.0]}, "ub has shape (3,), expected (2,)"),
        ({"scale": [1.0]}, "scale has shape (1,), expected (2,)"),
        ({"scale": [1.0, 0.0]}, "scale must be positive"),
        ({"backoff": [-1.0, 0.0]}, "backoff must be >= 0"),
        ({"lb": [2.0, 0.0]}, "lb must not exceed ub"),
    ],
)
def test_path_constraints_refuse_sizes_that_do_not_match_their_rows(
    change: dict, needle: str
) -> None:
    _path()  # the unchanged rows are fine
    with pytest.raises(ValueError) as err:
        _path(**change)
    assert needle in str(err.value)


def test_a_plant_refuses_a_right_hand_side_of_other_sizes_than_its_names() -> None:
    import dataclasses

    import casadi as ca

    plant = _reactor()
    x, u, d = ca.SX.sym("x", 4), ca.SX.sym("u", 1), ca.SX.sym("d", 2)
    rhs = ca.Function("f", [x, u, d], [x])
    with pytest.raises(ValueError, match=r"sizes \(4, 1, 1\) .* it takes \(4, 1, 2\) -> 4"):
        dataclasses.replace(plant, rhs=rhs)
    with pytest.raises(ValueError, match="path constraints must take x of size 4"):
        dataclasses.replace(plant, path=_path(h=_h(2, n_x=3), names=("a", "b")))


def test_check_plant_names_a_disturbance_field_of_the_wrong_length() -> None:
    from ilcirl_core.config import ConfigError, load_config
    from ilcirl_core.stages import check_plant

    check_plant(load_config(QUICK))  # the shipped config builds
    for field, value, allowed in (
        ("disturbance.offset", "[-5.0, 1.0]", "1 disturbance input ('d',); give one value for"),
        ("disturbance.m", "[0.06, 0.06, 0.06]", "2 online outputs ('T', 'T_J'); give one value"),
        ("disturbance.n", "[0.005]", "2 lab outputs ('C_A', 'C_B')"),
        ("ltv.sigma_d", "[1.0, 1.0]", "1 disturbance input ('d',); give one value for all or 1"),
        (
            "ltv.sigma_u",
            "[0.1, 0.1]",
            "2 values, but plant kind 'batch_reactor' has 1 input ('F',)",
        ),
        ("ilc.P0_scale", "[]", "0 values, but plant kind 'batch_reactor' has 1 disturbance"),
        ("ilc.P0_offset_scale", "[1.0, 0.0]", "has 1 disturbance input ('d',)"),
    ):
        cfg = load_config(QUICK, [f"{field}={value}"])
        with pytest.raises(ConfigError, match=rf"'{re.escape(field)}' = \[") as err:
            check_plant(cfg)
        assert allowed in str(err.value)


def test_check_plant_says_which_plant_its_builder_could_not_make(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from ilcirl_core.config import ConfigError, load_config
    from ilcirl_core.stages import check_plant

    def broken(p: BatchReactorConfig):
        if p.kinetics_scale != 1.0:
            raise RuntimeError("no kinetics fitted for this scale")
        return make_batch_reactor(p)

    plants = dict(plant_registry._PLANTS)
    plants["batch_reactor"] = plant_registry.PlantEntry(BatchReactorConfig, broken)
    monkeypatch.setattr(plant_registry, "_PLANTS", plants)
    check_plant(load_config(QUICK))
    cfg = load_config(QUICK, ["disturbance.plant_overrides.kinetics_scale=1.05"])
    with pytest.raises(ConfigError) as err:
        check_plant(cfg)
    assert str(err.value) == (
        "plant kind 'batch_reactor': building the true plant from the config failed: "
        "RuntimeError: no kinetics fitted for this scale"
    )


def test_fields_a_plant_of_ones_own_leaves_at_the_reactors_values_are_named(
    tmp_path: Path,
) -> None:
    kept = ("disturbance.offset", "ltv.sigma_u", "ltv.sigma_d", "ilc.P0_scale")
    text = TANK.read_text()
    lines = [
        ln for ln in text.splitlines() if not ln.strip().startswith(("offset:", "sigma_", "P0_"))
    ]
    unset = tmp_path / "tank_unset.yaml"
    unset.write_text("\n".join(lines) + "\n")
    env = _env(
        PYTHONPATH=str(EXAMPLES), ILCIRL_PLANT_MODULES="heated_tank", ILCIRL_DATA_DIR=str(tmp_path)
    )
    out = {}
    for name, path in (("shipped", TANK), ("unset", unset)):
        res = _ilcirl("status", path, env)
        assert res.returncode == 0, res.stderr[-2000:]
        out[name] = [ln for ln in res.stdout.splitlines() if ln.startswith("warning:")]
    assert out["shipped"] == []  # the example sets every field in its plant's units
    (warning,) = out["unset"]
    assert f"leaves {', '.join(kept)} at their defaults, the batch reactor's values" in warning
    assert "plant kind 'heated_tank' is a plant of your own" in warning


def test_a_run_whose_plant_cannot_be_built_stops_before_prefect_and_mlflow(
    tmp_path: Path,
) -> None:
    source = (EXAMPLES / "heated_tank.py").read_text()
    broken = source.replace("x0=np.asarray(p.x0, float),", "x0=np.asarray([*p.x0, 0.0], float),")
    assert broken != source
    (tmp_path / "heated_tank.py").write_text(broken)
    data = tmp_path / "data"
    env = _env(
        PYTHONPATH=str(tmp_path), ILCIRL_PLANT_MODULES="heated_tank", ILCIRL_DATA_DIR=str(data)
    )
    for command in ("run", "status"):
        res = _ilcirl(command, TANK, env)
        assert res.returncode == 2, res.stderr[-2000:]
        assert res.stderr.strip().splitlines()[-1] == (
            f"ilcirl {command}: plant kind 'heated_tank': building the model from the config "
            "failed: ValueError: plant 'heated_tank': x0 has shape (3,), expected (2,)"
        )
        assert "Traceback" not in res.stderr and "Prefect server" not in res.stderr
    assert not (data / "mlflow.db").exists()
    assert not any((data / "artifacts").iterdir())


def test_a_sweep_checks_each_scenarios_plants_before_it_starts() -> None:
    from flows.sweep_grid import branch_configs
    from ilcirl_core.config import ConfigError

    assert len(branch_configs(str(QUICK), ["paper", "mismatch"], [0, 1])) == 4
    with pytest.raises(ConfigError, match=r"'disturbance\.v' = \[0\.3, 0\.3\]: 2 values"):
        branch_configs(str(QUICK), ["paper"], [0], ["disturbance.v=[0.3, 0.3]"])


#: computes rto, ltv and ilc_study through the stage tasks in this process (no stage pool)
#: on the store of ILCIRL_DATA_DIR and prints ilc_study's table checksums
THREE_STAGES = """
import json, sys
import tasks.ilc_study, tasks.ltv, tasks.rto
from ilcirl_core.config import load_config
cfg = load_config(sys.argv[1], ["ilc.batches=2", "ltv.validation_batches=1"])
rto = tasks.rto.run.fn(cfg).result()
ltv = tasks.ltv.run.fn(cfg, {"rto": rto}).result()
ilc = tasks.ilc_study.run.fn(cfg, {"rto": rto, "ltv": ltv}).result()
print(json.dumps({f: v["sha256"] for f, v in ilc["files"].items() if f.endswith(".parquet")}))
"""


@pytest.mark.slow
def test_a_stage_in_the_runs_own_process_gives_the_bits_of_a_stage_process(
    tmp_path: Path,
) -> None:
    """A stage process runs BLAS on one thread; the run's own process would use every core.
    On the fed-batch example the informer's study came out 1e-14 apart on one and on two
    threads, so a stage computed beside another (in a stage process) and the same stage
    computed alone (in the run's process) gave different artifacts."""
    sums = []
    for threads in ("1", "2"):
        env = _env(
            PYTHONPATH=f"{REPO}{os.pathsep}{EXAMPLES}",
            ILCIRL_PLANT_MODULES="fedbatch_reactor",
            ILCIRL_DATA_DIR=str(tmp_path / f"data-{threads}"),
            OPENBLAS_NUM_THREADS=threads,
            OMP_NUM_THREADS=threads,
        )
        res = subprocess.run(
            [sys.executable, "-c", THREE_STAGES, str(EXAMPLES / "fedbatch_reactor.yaml")],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        sums.append(json.loads(res.stdout.splitlines()[-1]))
    assert sums[0] == sums[1] and "trajectories.parquet" in sums[0]
