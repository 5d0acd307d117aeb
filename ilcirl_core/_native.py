"""Guard against native libraries that write to the process's standard output."""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def quiet_native_stdout() -> Iterator[None]:
    """Discard what C code writes to file descriptor 1 inside the block.

    qpOASES prints its licence banner from C whenever a solver instance is created or first
    used; that is not the core's to print. Python-level output is flushed first and C's
    stdio buffers are flushed before the descriptor is restored, so nothing leaks later.
    """
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (captured): nothing to do
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    libc = ctypes.CDLL(None)
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, fd)
        os.close(saved)
