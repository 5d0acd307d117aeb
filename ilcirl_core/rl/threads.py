"""How torch runs a stage's training: one thread, no argument checks of distributions.

On a shared CPU one thread is several times faster than two (thread hand-off dominates),
and the stages use it for every training run. The checks torch runs on the parameters of
every distribution it builds (PPO builds one per step and per minibatch) change no
number and cost a few percent of a training run, so the stages switch them off."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import torch as th

_F = TypeVar("_F", bound=Callable[..., Any])


@contextlib.contextmanager
def torch_threads(n: int = 1) -> Iterator[None]:
    """Run a block with ``n`` torch threads, restoring the previous count afterwards.

    The networks are tiny; on a shared CPU one thread is several times faster than two
    (thread hand-off dominates), and the stages use it for every training run.
    """
    old = th.get_num_threads()
    th.set_num_threads(n)
    try:
        yield
    finally:
        th.set_num_threads(old)


@contextlib.contextmanager
def unchecked_distributions() -> Iterator[None]:
    """Run a block without torch's argument validation of distributions, then restore it."""
    old = th.distributions.Distribution._validate_args
    th.distributions.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        th.distributions.Distribution.set_default_validate_args(old)


def single_thread(fn: _F) -> _F:
    """Decorator: run ``fn`` with one torch thread (see :func:`torch_threads`) and without
    distribution argument checks (:func:`unchecked_distributions`)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with torch_threads(1), unchecked_distributions():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
