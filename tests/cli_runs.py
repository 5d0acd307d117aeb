"""The installed ``ilcirl`` command run to its end, and how it ended.

The end-to-end tests that run ``ilcirl run`` or ``ilcirl sweep`` on a temporary Prefect
server (``tests/test_flow.py``, ``tests/test_cluster.py``) also check, with
:func:`assert_exits_promptly`, that the command ends right after its summary: the logs
still queued for the server are delivered before it stops, nothing is retried against a
stopped server, no error is printed.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ILCIRL = Path(sys.executable).with_name("ilcirl")

#: the last line of a command's summary
SUMMARY_END = "wall time"
#: seconds a command may take to end after its summary
EXIT_LIMIT_S = 10.0


@dataclass(frozen=True)
class CliRun:
    """One finished command: its exit code, its output (standard error merged in), and
    the seconds from its summary's last line to its end (``None``: no summary)."""

    returncode: int
    output: str
    after_summary_s: float | None


def run_cli(
    args: list[str], env: dict[str, str], cwd: Path | None = None, timeout_s: float = 900
) -> CliRun:
    """Run ``ilcirl *args`` to its end, reading its output as it comes."""
    proc = subprocess.Popen(
        [str(ILCIRL), *args],
        env=env,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines, t_summary = [], None
    assert proc.stdout is not None
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith(SUMMARY_END):
                t_summary = time.monotonic()
        proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    t_end = time.monotonic()
    return CliRun(proc.returncode, "".join(lines), None if t_summary is None else t_end - t_summary)


def assert_exits_promptly(run: CliRun) -> None:
    """The command succeeded and ended within :data:`EXIT_LIMIT_S` of its summary, with no
    traceback, no failed delivery to the Prefect API and no coroutine left un-awaited
    (the sweep workers' drain of their logs)."""
    out = run.output
    assert run.returncode == 0, out[-3000:]
    assert run.after_summary_s is not None, out[-3000:]
    assert run.after_summary_s < EXIT_LIMIT_S, (
        f"exited {run.after_summary_s:.1f} s after its summary"
    )
    assert "Error logging to API" not in out
    assert "Traceback" not in out
    assert "never awaited" not in out
