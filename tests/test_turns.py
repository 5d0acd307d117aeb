"""Who gets a free stage process: :class:`tasks._pool.Turns`, with threads for stages."""

from __future__ import annotations

import threading
import time

from tasks._pool import Turns


def _stage(turns: Turns, name: str, priority: float, order: list[str], hold: threading.Event):
    def run() -> None:
        with turns.take(priority):
            order.append(name)
            hold.wait(30)

    t = threading.Thread(target=run, name=name, daemon=True)
    t.start()
    return t


def _until(cond, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def test_stages_asking_together_start_by_priority() -> None:
    turns, order, go = Turns(1, settle_s=0.3), [], threading.Event()
    go.set()
    low = _stage(turns, "low", 1.0, order, go)
    high = _stage(turns, "high", 5.0, order, go)
    for t in (low, high):
        t.join(10)
    assert order == ["high", "low"]


def test_a_given_back_worker_goes_to_the_stage_its_result_lets_start() -> None:
    """``ilc_study`` (short) waits since the start; ``pretrain`` ends and ``online`` asks
    just after: ``online`` gets the worker."""
    turns, order = Turns(1, settle_s=0.01, handoff_s=1.0), []
    pretrain_done, rest = threading.Event(), threading.Event()
    rest.set()
    pretrain = _stage(turns, "pretrain", 116.0, order, pretrain_done)
    _until(lambda: order == ["pretrain"])
    ilc = _stage(turns, "ilc_study", 2.7, order, rest)
    time.sleep(0.1)  # ilc_study is waiting
    pretrain_done.set()
    pretrain.join(10)
    time.sleep(0.05)  # the downstream stage asks a moment after the worker came back
    online = _stage(turns, "online", 61.0, order, rest)
    for t in (online, ilc):
        t.join(20)
    assert order == ["pretrain", "online", "ilc_study"]


def _waiting_behind_first(
    turns: Turns, first_cost: float, name: str, cost: float, order: list[str]
) -> tuple[threading.Thread, threading.Thread, threading.Event]:
    """``first`` holds the only worker and ``name`` waits for it: both threads, and the
    event that ends ``first``."""
    first_done, rest = threading.Event(), threading.Event()
    rest.set()
    first = _stage(turns, "first", first_cost, order, first_done)
    _until(lambda: order == ["first"])
    waiting = _stage(turns, name, cost, order, rest)
    time.sleep(0.05)
    return first, waiting, first_done


def test_without_a_newcomer_the_waiting_stage_gets_the_worker_after_the_handoff() -> None:
    turns, order = Turns(1, settle_s=0.01, handoff_s=0.3), []
    first, low, first_done = _waiting_behind_first(turns, 100.0, "low", 1.0, order)
    first_done.set()
    for t in (first, low):
        t.join(10)
    assert order == ["first", "low"]


def test_a_more_urgent_waiting_stage_is_not_held_back() -> None:
    turns, order = Turns(1, settle_s=0.01, handoff_s=60.0), []
    first, urgent, first_done = _waiting_behind_first(turns, 1.0, "urgent", 50.0, order)
    first_done.set()
    _until(lambda: order == ["first", "urgent"])  # well before the 60-s handoff
    for t in (first, urgent):
        t.join(10)
