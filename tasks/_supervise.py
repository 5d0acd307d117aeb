"""Child servers that die with their parent, however the parent ends.

The temporary Prefect server and ``ilcirl ui``'s MLflow server are started here, by a tiny
supervisor process rather than directly. The supervisor starts the server in a process
group of its own (so its workers go with it), reports the server's pid, and then waits on
a pipe whose other end only the parent holds. When the parent ends — normally, by an
exception, by ``kill -9`` or by the OOM killer — the kernel closes its end, the supervisor
reads end-of-file and stops the whole group (SIGTERM, then SIGKILL after a grace period).
Because the supervisor starts the server, there is no moment at which a server runs
unwatched. The supervisor exits with the server's exit code.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

_SUPERVISOR = """
import os, select, signal, subprocess, sys, time
cmd_fd, report_fd, grace = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
server = subprocess.Popen(sys.argv[4:], start_new_session=True)
os.write(report_fd, f"{server.pid}\\n".encode())
os.close(report_fd)
def alive():
    try:
        os.killpg(server.pid, 0)
    except ProcessLookupError:
        return False
    return True
while server.poll() is None:
    ready, _, _ = select.select([cmd_fd], [], [], 0.2)
    if ready:  # a stop request, or end-of-file: the parent is gone
        break
if server.poll() is None or alive():
    try:
        os.killpg(server.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    end = time.monotonic() + grace
    while alive() and time.monotonic() < end:
        server.poll()
        time.sleep(0.05)
    if alive():
        try:
            os.killpg(server.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    server.wait()
code = server.returncode
sys.exit(code if code >= 0 else 128 - code)
"""


def child_pids(pid: int | None = None) -> list[int]:
    """The direct children of process ``pid`` (default: this one); Linux only (``/proc``),
    an empty list elsewhere."""
    out: set[int] = set()
    for task in Path(f"/proc/{pid or os.getpid()}/task").glob("*"):
        with contextlib.suppress(OSError, ValueError):
            out.update(int(c) for c in (task / "children").read_text().split())
    return sorted(out)


def stop_children(signum: int, grace_s: float, pids: Sequence[int] | None = None) -> list[int]:
    """Send ``signum`` to this process's children, SIGKILL those left after ``grace_s``.

    Returns the pids that had to be killed. A child that already exited is skipped; the
    children are reaped by whoever started them (their ``Popen``), so an exited one is a
    zombie until then, and counts as gone.
    """
    pids = list(child_pids() if pids is None else pids)
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signum)
    end = time.monotonic() + grace_s
    while (left := [p for p in pids if process_running(p)]) and time.monotonic() < end:
        time.sleep(0.05)
    for pid in left:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    return left


def process_running(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return not Path("/proc").is_dir()
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


class Supervised:
    """A server in its own process group, stopped with this process at the latest.

    Parameters
    ----------
    args
        The server's command line.
    grace_s
        Seconds between SIGTERM and SIGKILL when the group is stopped.
    **popen
        More :class:`subprocess.Popen` arguments for the server (``env``, ``stdout``, ...);
        the server inherits them through its supervisor.
    """

    def __init__(self, args: Sequence[str], grace_s: float = 5.0, **popen: Any) -> None:
        self.grace_s = grace_s
        cmd_read, self._cmd_write = os.pipe()
        report_read, report_write = os.pipe()
        fds = [str(cmd_read), str(report_write), str(grace_s)]
        try:
            self.supervisor = subprocess.Popen(
                [sys.executable, "-c", _SUPERVISOR, *fds, *args],
                pass_fds=(cmd_read, report_write),
                start_new_session=True,
                stdin=subprocess.DEVNULL,
                **popen,
            )
        finally:
            os.close(cmd_read)
            os.close(report_write)
        with os.fdopen(report_read) as report:
            line = report.readline().strip()
        self.pid = int(line) if line else -1
        atexit.register(self.stop)

    def running(self) -> bool:
        """Whether the server has not exited yet."""
        return self.supervisor.poll() is None

    def signal(self, signum: int) -> None:
        """Send ``signum`` to the server's whole process group."""
        if self.pid > 0:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, signum)

    def stop(self) -> int | None:
        """Stop the server's group (SIGTERM, then SIGKILL after ``grace_s``); return its code.

        Idempotent; also called at interpreter exit.
        """
        if self._cmd_write >= 0:
            with contextlib.suppress(OSError):
                os.write(self._cmd_write, b"s")
            os.close(self._cmd_write)
            self._cmd_write = -1
        try:
            return self.supervisor.wait(timeout=self.grace_s + 10)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self.supervisor.kill()
            return self.supervisor.wait()
