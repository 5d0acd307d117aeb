"""The code that docs/method.md cites exists where it says, and the config fields the docs
name are fields.

``docs/method.md`` maps the paper to the code with citations in backticks: ``path.py::name``
(a path under ``ilcirl_core/`` unless it starts with a top-level package), where ``name``
may be dotted (``Class.method``), may carry a call (``ILCQP(track_weight=...)``) and may be
several names separated by `` / ``. Every cited name must resolve by import and ``getattr``
in the cited module and be defined there (not merely imported), and every cited ``.py``
file must exist.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import get_args

import pytest

ROOT = Path(__file__).resolve().parents[1]
METHOD = ROOT / "docs" / "method.md"
PACKAGES = ("ilcirl_core", "tasks", "flows")

#: one citation: ``path.py::name`` or ``path.py::name / name``, a call's arguments allowed
CITATION = re.compile(
    r"^(?P<path>[A-Za-z_][\w/]*\.py)::"
    r"(?P<names>[A-Za-z_][\w.]*(?:\([^`]*\))?(?: / [A-Za-z_][\w.]*(?:\([^`]*\))?)*)$"
)
SPAN = re.compile(r"`([^`\n]+)`")


def _spans() -> list[str]:
    return SPAN.findall(METHOD.read_text(encoding="utf-8"))


def _module_name(path: str) -> str:
    parts = path.removesuffix(".py").split("/")
    if parts[0] not in PACKAGES:
        parts = ["ilcirl_core", *parts]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def citations() -> list[tuple[str, str, str]]:
    """``(citation, module, dotted name)`` for every name cited with ``::``.

    Raises
    ------
    ValueError
        For a span with ``::`` that is not a well-formed citation (so none is skipped).
    """
    out = []
    for span in _spans():
        if "::" not in span:
            continue
        m = CITATION.match(span)
        if m is None:
            raise ValueError(f"docs/method.md: malformed citation `{span}`")
        module = _module_name(m["path"])
        for name in m["names"].split(" / "):
            out.append((span, module, name.split("(", 1)[0]))
    return out


def cited_files() -> list[str]:
    """Every ``.py`` path cited in backticks (with or without ``::name``)."""
    files = {span.split("::", 1)[0] for span in _spans()}
    return sorted(f for f in files if re.fullmatch(r"[A-Za-z_][\w/]*\.py", f))


def test_the_parser_finds_the_citations() -> None:
    found = citations()
    assert len(found) >= 40, f"only {len(found)} citations found in {METHOD}"
    modules = {module for _, module, _ in found}
    assert {"ilcirl_core.qp", "ilcirl_core.rl.ppo", "ilcirl_core.kalman"} <= modules


@pytest.mark.parametrize(("citation", "module", "name"), citations())
def test_a_cited_name_resolves_in_its_module(citation: str, module: str, name: str) -> None:
    try:
        obj: object = importlib.import_module(module)
    except ImportError as err:
        pytest.fail(f"docs/method.md cites `{citation}`: module {module} not importable ({err})")
    where = module
    for i, attr in enumerate(name.split(".")):
        if not hasattr(obj, attr):
            pytest.fail(f"docs/method.md cites `{citation}`: {where} has no {attr!r}")
        obj, where = getattr(obj, attr), f"{where}.{attr}"
        if i == 0:
            defined_in = getattr(obj, "__module__", module)
            assert defined_in == module, (
                f"docs/method.md cites `{citation}`: {attr} is defined in {defined_in}, "
                f"not in {module}"
            )


@pytest.mark.parametrize("path", cited_files())
def test_a_cited_file_exists(path: str) -> None:
    candidates = [ROOT / path, ROOT / "ilcirl_core" / path]
    assert any(p.is_file() for p in candidates), f"docs/method.md cites `{path}`: no such file"


def _config_fields(section: str) -> set[str]:
    """The field names of config section ``section`` (of every plant kind for ``plant``)."""
    from ilcirl_core.config import ExperimentConfig

    def models(t: object) -> list[type]:
        if isinstance(t, type) and hasattr(t, "model_fields"):
            return [t]
        return [m for arg in get_args(t) for m in models(arg)]

    annotation = ExperimentConfig.model_fields[section].annotation
    return {name for model in models(annotation) for name in model.model_fields}


def config_mentions() -> list[tuple[str, str, str]]:
    """``(file, section, field)`` for every ``section.field`` in backticks in README.md and
    docs/*.md whose first part is a config section (``ilc.batches``, ``--set
    online.seeds=[0, 1]``); module files such as ``ilc.py`` are not mentions."""
    from ilcirl_core.config import ExperimentConfig

    sections = set(ExperimentConfig.model_fields)
    dotted = re.compile(r"^([a-z_]+)\.([A-Za-z_]\w*)(?:\.\w+)*(?:\s*[=:].*)?$")
    found = set()
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for span in SPAN.findall(doc.read_text(encoding="utf-8")):
            for piece in re.split(r"[ ,]+", span):
                m = dotted.match(piece)
                if m and m[1] in sections and m[2] != "py":
                    found.add((doc.name, m[1], m[2]))
    return sorted(found)


def test_the_docs_mention_config_fields() -> None:
    assert len(config_mentions()) > 50  # the parser finds them
    assert ("README.md", "ilc", "batches") in config_mentions()


@pytest.mark.parametrize(("doc", "section", "field"), config_mentions())
def test_a_config_field_the_docs_name_exists(doc: str, section: str, field: str) -> None:
    """A renamed or misplaced field in the docs would send a user's ``--set`` to an error."""
    assert field in _config_fields(section), (
        f"{doc} names `{section}.{field}`; the fields of {section!r} are "
        f"{sorted(_config_fields(section))}"
    )
