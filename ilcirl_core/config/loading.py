"""Loading a config: YAML plus dotted overrides (``ilc.batches=20``), every bad value reported.

Every bad value fails at load time with a :class:`ConfigError` naming the field, the value
and what is allowed, before any compute; the raw data is checked field by field first
(:func:`_raw_problems`) so that all problems are reported at once."""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Hashable
from pathlib import Path
from typing import Annotated, Any, Union, get_args, get_origin

import yaml
from pydantic import BaseModel, ValidationError

from ilcirl_core.config.experiment import ExperimentConfig
from ilcirl_core.config.sections import ConfigError
from ilcirl_core.plant_registry import PlantPluginError, check_plugin_plants

#: the configs shipped with the repository (``configs/``), named when a path is missing
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def _format_errors(err: ValidationError) -> str:
    errors = _one_branch(err.errors())
    locs = [tuple(e["loc"]) for e in errors]
    lines = []
    for e in errors:
        if any(o[: len(e["loc"])] == tuple(e["loc"]) and o != tuple(e["loc"]) for o in locs):
            continue  # a container's error caused by its item's error: the item says it
        shown_loc, _ = _section_at(tuple(e["loc"]))
        loc = ".".join(shown_loc) or "<root>"
        value = e.get("input")
        if isinstance(value, list | tuple):
            shown = f" = {list(value)!r}"
        else:
            shown = "" if isinstance(value, dict) else f" = {value!r}"
        msg = e["msg"]
        if e["type"] == "union_tag_invalid":  # a section of several kinds (the plant's)
            ctx = e.get("ctx", {})
            loc, shown = f"{loc}.kind", f" = {ctx.get('tag')!r}"
            msg = (
                f"not a kind; the kinds are {ctx.get('expected_tags')} (a plant of your "
                "own: its module named in ILCIRL_PLANT_MODULES or by an entry point of group "
                "'ilcirl.plants', docs/own_plant.md)"
            )
        if (
            e["type"] == "missing"
            and isinstance(e["loc"][-1], int)
            and isinstance(value, list | tuple)
        ):
            # an item of a fixed-length tuple: name the field and its length, once
            loc, shown = loc.rsplit(".", 1)[0], f" = {list(value)!r}"
            given = f"{len(value)} value{'' if len(value) == 1 else 's'} given"
            msg = f"{given}, {_tuple_length(tuple(e['loc'])[:-1])} needed"
        if e["type"] in ("tuple_type", "list_type") and not isinstance(value, dict | list | tuple):
            msg += f"; give a list, e.g. [{value}]"  # YAML's flow form, as in --set a.b=[1, 2]
        parent, model = _section_at(tuple(e["loc"])[:-1])
        if e["type"] == "extra_forbidden" and model is not None:
            known = sorted(model.model_fields)
            kind = model.model_fields.get("kind")
            of = f"'{'.'.join(parent)}'" + (f" (kind {kind.default!r})" if kind else "")
            msg = (
                f"not a field; the fields of {of} are {known}"
                if parent
                else (f"not a section; the sections are {known}")
            )
        line = f"config field '{loc}'{shown}: {msg}"
        if line not in lines:  # a tuple short of several items: one line
            lines.append(line)
    return _one_message(lines)


#: what pydantic puts into an error's location for the scalar member of a union
_SCALAR_TAGS = frozenset({"float", "int", "bool", "str"})


def _union_tag_at(loc: tuple[Any, ...]) -> int | None:
    """Where ``loc`` holds the member of a field of type ``X | tuple[X, ...]`` that pydantic
    tried (``disturbance.v.float``, ``disturbance.v.tuple[float, ...].1``), else None."""
    for i in range(1, len(loc)):
        part = loc[i]
        if not (isinstance(part, str) and (part in _SCALAR_TAGS or part.startswith("tuple["))):
            continue
        _, model = _section_at(loc[: i - 1])
        field = model.model_fields.get(str(loc[i - 1])) if model is not None else None
        if field is not None and any(get_origin(m) is tuple for m in _members(field.annotation)):
            return i
    return None


def _one_branch(errors: list[Any]) -> list[Any]:
    """The errors of a value given to a field of type ``X | tuple[X, ...]``, from the one
    member the value was meant for: a list's from the tuple's (its items' errors), any
    other value's from the scalar's, with a hint that a list is allowed. The member's name
    is left out of the location, so the error names the field (or its item) as written."""
    at = [_union_tag_at(tuple(e["loc"])) for e in errors]
    as_list: dict[tuple[Any, ...], bool] = {}  # per field: was it given a list?
    for i, e in zip(at, errors, strict=True):
        if i is not None:
            field = tuple(e["loc"])[:i]
            is_list = len(e["loc"]) > i + 1 or isinstance(e.get("input"), list | tuple)
            as_list[field] = as_list.get(field, False) or is_list
    out: list[Any] = []
    for i, e in zip(at, errors, strict=True):
        if i is None:
            out.append(e)
            continue
        field = tuple(e["loc"])[:i]
        if str(e["loc"][i]).startswith("tuple[") != as_list[field]:
            continue  # the member the value was not meant for
        msg = e["msg"] if as_list[field] else f"{e['msg']} (or a list: one value per component)"
        out.append({**e, "loc": (*field, *tuple(e["loc"])[i + 1 :]), "msg": msg})
    return out


def _tuple_length(loc: tuple[Any, ...]) -> int | str:
    """The number of items of the fixed-length tuple field at ``loc`` ("more" if unknown)."""
    _, model = _section_at(loc[:-1])
    field = model.model_fields.get(str(loc[-1])) if model is not None else None
    for m in _members(field.annotation) if field is not None else []:
        args = get_args(m)
        if get_origin(m) is tuple and args and Ellipsis not in args:
            return len(args)
    return "more"


def _section_at(loc: tuple[Any, ...]) -> tuple[list[str], type[BaseModel] | None]:
    """The path of ``loc`` as a config file spells it and the model of the section there.

    pydantic puts the tag of a section of several kinds (the plant's ``kind``) into the
    location of an error inside it (``plant.batch_reactor.x``); it is left out of the path
    (``plant.x``) and chooses that kind's model. The model is ``None`` where ``loc`` is not
    one section (a list, a value).
    """
    model: type[BaseModel] | None = ExperimentConfig
    path: list[str] = []
    parts = list(loc)
    while parts:
        part = str(parts.pop(0))
        path.append(part)
        field = model.model_fields.get(part) if model is not None else None
        models = _models(field.annotation) if field is not None else []
        if len(models) > 1 and parts and _of_kind(models, parts[0]):
            models = _of_kind(models, parts.pop(0))
        model = models[0] if len(models) == 1 else None
    return path, model


def _one_message(lines: list[str]) -> str:
    if len(lines) == 1:
        return f"invalid configuration: {lines[0]}"
    return f"invalid configuration ({len(lines)} problems): " + "; ".join(lines)


def _strip(annotation: Any) -> Any:
    """``X`` from ``Annotated[X, ...]``."""
    while get_origin(annotation) is Annotated:
        annotation = get_args(annotation)[0]
    return annotation


def _members(annotation: Any) -> tuple[Any, ...]:
    """The members of a union (``X | Y``), else the annotation alone."""
    annotation = _strip(annotation)
    if get_origin(annotation) in (Union, type(int | str)):
        return tuple(_strip(a) for a in get_args(annotation))
    return (annotation,)


def _accepts_bool(annotation: Any) -> bool:
    return any(m is bool or m is Any for m in _members(annotation))


#: why a non-finite number is refused in a number field
NOT_FINITE = "must be a finite number"


def _text_number_problem(value: str, annotation: Any) -> str | None:
    """What is wrong with text that a number field would convert, or None.

    YAML keeps ``inf``, ``Infinity``, ``1e400`` (YAML 1.1 wants ``.inf``) and ``1e6`` (it
    wants ``1.0e+6``) as text; the validation would turn the first into a non-finite float
    and refuse the last as an unparseable integer. Fields that take text are left alone.
    """
    members = _members(annotation)
    if any(m is str or m is Any for m in members):
        return None
    try:
        number = float(value)
    except ValueError:
        return None
    if any(m is float for m in members):
        return None if math.isfinite(number) else NOT_FINITE
    if any(m is int for m in members) and math.isfinite(number):
        try:
            int(value)  # "12": the validation reads it as the integer it is
        except ValueError:
            return (
                "YAML reads this as text, not a number; write the whole number, or its "
                "exponent with a point and a sign (1.0e+6)"
            )
    return None


def _models(annotation: Any) -> list[type[BaseModel]]:
    """The config models among the members of ``annotation``."""
    return [m for m in _members(annotation) if isinstance(m, type) and issubclass(m, BaseModel)]


def _of_kind(models: list[type[BaseModel]], kind: object) -> list[type[BaseModel]]:
    """Those of ``models`` (the kinds of a section, the plant's) whose ``kind`` is ``kind``."""
    return [
        m for m in models if "kind" in m.model_fields and m.model_fields["kind"].default == kind
    ]


def _model_of(annotation: Any, value: dict[str, Any]) -> type[BaseModel] | None:
    """The config model a nested mapping is validated against (by ``kind`` for plants)."""
    models = _models(annotation)
    if len(models) > 1 and "kind" in value:
        models = _of_kind(models, value["kind"]) or models
    return models[0] if models else None


def _item_types(annotation: Any, n: int) -> list[Any]:
    """The annotation of each of ``n`` items of a tuple, list or dict value field."""
    for m in _members(annotation):
        args = [a for a in get_args(m) if a is not Ellipsis]
        if get_origin(m) is dict and len(args) == 2:
            return [args[1]] * n
        if get_origin(m) in (tuple, list) and args:
            return args if len(args) == n and Ellipsis not in get_args(m) else [args[0]] * n
    return [Any] * n


def _join(path: str, key: object) -> str:
    return f"{path}.{key}" if path else str(key)


def _raw_problems(value: Any, annotation: Any, path: str) -> list[str]:
    """Values a lax validation would silently convert: booleans taken as numbers or text,
    and ``inf``/``nan`` in a number field (they fail only deep inside the solvers)."""
    if isinstance(value, bool):
        if _accepts_bool(annotation):
            return []
        expected = " or ".join(
            sorted({getattr(m, "__name__", str(m)) for m in _members(annotation)})
        )
        return [
            f"config field '{path}' = {value!r}: a true/false value where {expected} is expected"
        ]
    problem = None
    if isinstance(value, float) and not math.isfinite(value):
        problem = NOT_FINITE
    elif isinstance(value, str):
        problem = _text_number_problem(value, annotation)
    if problem is not None:
        return [f"config field '{path}' = {value!r}: {problem}"]
    if isinstance(value, dict):
        model = _model_of(annotation, value)
        if model is not None:
            return [
                p
                for k, v in value.items()
                if k in model.model_fields
                for p in _raw_problems(v, model.model_fields[k].annotation, _join(path, k))
            ]
        items = _item_types(annotation, len(value))
        return [
            p
            for (k, v), t in zip(value.items(), items, strict=True)
            for p in _raw_problems(v, t, _join(path, k))
        ]
    if isinstance(value, list | tuple):
        items = _item_types(annotation, len(value))
        return [
            p
            for i, (v, t) in enumerate(zip(value, items, strict=True))
            for p in _raw_problems(v, t, f"{path}.{i}")
        ]
    return []


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key given twice in one mapping (PyYAML keeps the
    last one silently, so a section written twice would lose the first one's settings)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, yaml.Mark] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<:` merges; an explicit key wins
                continue
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, Hashable):  # PyYAML's own error says so
                continue
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while reading a mapping",
                    node.start_mark,
                    f"the key {key!r} is given twice (first on line {seen[key].line + 1}); "
                    "give each key once",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _missing_file(p: Path) -> ConfigError:
    """The error for a config path that does not exist, naming the configs that do."""
    shipped = sorted(CONFIG_DIR.glob("*.yaml")) if CONFIG_DIR.is_dir() else []
    hint = ""
    if shipped:
        near = CONFIG_DIR / (p.name if p.suffix else f"{p.name}.yaml")
        hint = f"; did you mean {str(near)!r}?" if near.is_file() else ""
        hint += f" (the configs shipped are {[f.name for f in shipped]} in {str(CONFIG_DIR)!r})"
    return ConfigError(f"config file {str(p)!r} does not exist{hint}")


def _yaml_problem(err: yaml.YAMLError) -> str:
    """One line for a YAML error: what is wrong and where (``line 3, column 5``)."""
    problem = getattr(err, "problem", None) or str(err).splitlines()[0]
    mark = getattr(err, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{problem}{where}"


def _parse_scalar(item: str, text: str) -> Any:
    try:
        return yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(
            f"override {item!r}: the value {text!r} is not valid YAML ({_yaml_problem(err)})"
        ) from None


def apply_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Apply dotted ``key.sub=value`` overrides (values parsed as YAML) to a raw dict."""
    out = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.field=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"override {item!r}: the field name {key!r} has an empty part")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: '{part}' is not a section")
        node[parts[-1]] = _parse_scalar(item, raw)
    return out


def config_from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Validate a raw dict into an :class:`ExperimentConfig` or raise :class:`ConfigError`.

    Besides each field's own bounds, a boolean is refused where a number or text is
    expected (a lax validation would take ``true`` as ``1``), and so is a non-finite number.
    """
    problems = _raw_problems(data, ExperimentConfig, "")
    if problems:
        raise ConfigError(_one_message(problems))
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err)) from None


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Load a YAML config file and apply dotted overrides.

    Parameters
    ----------
    path
        YAML file, e.g. ``configs/quick.yaml``.
    overrides
        ``section.field=value`` strings, values parsed as YAML.

    Returns
    -------
    ExperimentConfig
        The validated, frozen configuration.

    Raises
    ------
    ConfigError
        If the file is missing or malformed or any value is out of range.
    """
    try:
        check_plugin_plants()  # a plant module of the user's that did not load
    except PlantPluginError as err:
        raise ConfigError(str(err)) from None
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a directory; give a YAML file")
    if not p.is_file():
        raise _missing_file(p)
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"config file {str(p)!r} is not UTF-8 text (byte {err.object[err.start]:#04x} at "
            f"position {err.start})"
        ) from None
    except OSError as err:
        raise ConfigError(f"config file {str(p)!r} cannot be read: {err.strerror}") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # safe_load, repeated keys refused
    except yaml.YAMLError as err:
        raise ConfigError(
            f"config file {str(p)!r} is not valid YAML: {_yaml_problem(err)}"
        ) from None
    if data is None:
        raise ConfigError(
            f"config file {str(p)!r} is empty: a run needs its settings written down (start "
            "from configs/quick.yaml or configs/paper.yaml)"
        )
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a mapping at top level")
    if "name" not in data:  # named after its file, not after the paper's config
        data = {"name": name_from_file(p), **data}
    merged = apply_overrides(data, overrides)
    try:
        return config_from_dict(merged)
    except ConfigError as err:  # say where the values came from
        given = f"config file {str(p)!r}"
        if overrides:
            given += " with the overrides " + ", ".join(overrides)
        raise ConfigError(f"{err} (in {given})") from None


def name_from_file(path: Path) -> str:
    """The run name of a config file that gives none: its file name without the suffix,
    each character the name does not allow replaced by ``_`` (``my config+v2.yaml`` →
    ``my config_v2``), ``config`` if nothing is left."""
    name = re.sub(r"[^A-Za-z0-9_. \-]", "_", path.stem).strip(" _.-")[:100]
    return name or "config"
