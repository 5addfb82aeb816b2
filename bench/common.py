"""Helpers for the benchmarks: pinning, medians, free ports, starting servers as processes."""

from __future__ import annotations

import contextlib
import os
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def pin(cpu: int) -> None:
    """Pin this process to one CPU (if the machine lets us)."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {cpu % (os.cpu_count() or 1)})


def steal_ms(cpus: set[int] | frozenset[int]) -> float:
    """Time the hypervisor ran something else while these (virtual) CPUs had work, ms since
    boot (/proc/stat's steal column, in USER_HZ ticks): a stall no guest scheduler can prevent."""
    hz = os.sysconf("SC_CLK_TCK")
    total = 0
    for line in Path("/proc/stat").read_text().splitlines():
        name, *fields = line.split()
        if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cpus:
            total += int(fields[7])
    return 1000.0 * total / hz


def median(xs: Sequence[float]) -> float:
    return float(statistics.median(xs))


def percentile(xs: Sequence[float], q: float) -> float:
    s = sorted(xs)
    if not s:
        return float("nan")
    k = min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))
    return s[k]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 120.0) -> None:
    """Until something listens on ``port``: generous, since a soft-PLC serving a family member
    first runs its step test for the safe gains, and on a loaded 2-core machine (a 50-min
    bench.robust beside a make test) 20 s was not enough and lost the whole bench."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
            return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on {port}")


def soft_plc(port: int, speed: str | float, *extra: str) -> list[str]:
    """The ``python -m`` arguments of a soft-PLC on ``port`` at ``speed``, logging errors only."""
    return ["-m", "plc_emulator.cli", "serve", "--port", str(port), "--speed", str(speed),
            "--log-level", "error", *extra]  # fmt: skip


@contextlib.contextmanager
def process(args: list[str], *, cpu: int | None = None) -> Iterator[subprocess.Popen[bytes]]:
    """A child process (pinned to ``cpu``), stopped with SIGTERM at the end."""
    cmd = [sys.executable, *args]
    if cpu is not None and sys.platform.startswith("linux"):
        cmd = ["taskset", "-c", str(cpu % (os.cpu_count() or 1)), *cmd]
    p = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=ROOT,
    )
    try:
        yield p
    finally:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def member_files(tank: Any, tmp: Path) -> tuple[Path, Path]:
    """A member tank's files for a soft-PLC and the HMI in ``tmp``: its plant file (for
    ``--plant``) and the register map with its ranges (for ``--map``)."""
    import json

    from plc_emulator.config import EmulatorConfig
    from plc_emulator.scan import load_map

    plant = tmp / "tank.toml"
    plant.write_text(tank.as_toml(), encoding="utf-8")
    regmap = load_map(EmulatorConfig(plant=tank))
    path = tmp / "map.json"
    path.write_text(json.dumps(regmap.overlay_on(load_map(EmulatorConfig()))), encoding="utf-8")
    return plant, path
