"""`tanklab` run as a user runs it: a child process, no standard input, output captured."""

from __future__ import annotations

import subprocess
import sys

TANKLAB = [sys.executable, "-m", "tanklab.cli"]


def run_tanklab(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*TANKLAB, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        stdin=subprocess.DEVNULL,
    )
