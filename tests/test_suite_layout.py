"""How the suite is split between its test processes (``tests/conftest.py``)."""

from __future__ import annotations

import pytest

from tests.conftest import HEAVY_FIRST, REPO, SHARE_QUICK_RUN


def _group(item: pytest.Item) -> str:
    (mark,) = list(item.iter_markers("xdist_group"))
    return str(mark.args[0])


def test_every_user_of_the_session_pipeline_run_is_in_its_group(request: pytest.FixtureRequest):
    """A file that starts using ``quick_run`` without joining the group would compute the
    pipeline run again in the other test process."""
    items = request.session.items
    users = {item.path.name for item in items if "quick_run" in item.fixturenames}
    assert users <= set(SHARE_QUICK_RUN), users - set(SHARE_QUICK_RUN)
    for item in items:
        expected = "quick_run" if item.path.name in SHARE_QUICK_RUN else item.path.name
        assert _group(item) == expected, item.nodeid


def test_the_heavy_files_exist_and_are_collected_first(request: pytest.FixtureRequest):
    for name in HEAVY_FIRST:
        assert (REPO / "tests" / name).is_file(), name
    names = [item.path.name for item in request.session.items]
    heavy = [n for n in names if n in HEAVY_FIRST]
    assert names[: len(heavy)] == heavy  # nothing else before them
    order = list(dict.fromkeys(heavy))
    assert order == [n for n in HEAVY_FIRST if n in order]
