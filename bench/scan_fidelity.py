"""Benchmark 3: scan fidelity at speed 1 (100 ms scans) with 16 clients polling at 10 Hz.

The soft-PLC runs in this process (pinned to CPU 0, so its scan start times can be logged);
the 16 pollers run in a child process on CPU 1. Baseline in the same run: the same PLC with no
clients, and the machine's own floor: a bare loop that sleeps to each 100 ms deadline (no
asyncio, no PLC) for as long, on the same CPU. A virtual machine that stalls its vCPU shows
up in that floor. Scan period error = (start of scan n) - (start of scan n-1) - 100 ms.
Targets: p99 |period error| <= 2 ms, zero overruns.
Usage: python bench/scan_fidelity.py [--seconds 60] [--baseline-seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import subprocess
import sys
import time
from collections import deque

from bench.common import ROOT, median, percentile, pin
from plc_emulator.config import EmulatorConfig
from plc_emulator.plc import SoftPlc


async def run(seconds: float, clients: int) -> tuple[list[float], int, int]:
    plc = SoftPlc(EmulatorConfig(port=0, speed=1.0, seed=0))
    plc.engine.start_log = deque()
    async with plc:
        polled = 0
        await asyncio.sleep(1.0)
        over0 = plc.engine.overruns
        window_start = time.monotonic()
        if clients:
            proc = await asyncio.create_subprocess_exec(
                "taskset",
                "-c",
                "1",
                sys.executable,
                "-m",
                "bench.pollers",
                str(plc.port),
                str(clients),
                "10",
                str(seconds),
                cwd=ROOT,
                stdout=subprocess.PIPE,
            )
            assert proc.stdout is not None
            await asyncio.wait_for(proc.stdout.readline(), timeout=30)  # "polling"
            window_start = time.monotonic()
            over0 = plc.engine.overruns
            out, _ = await asyncio.wait_for(proc.communicate(), timeout=seconds + 60)
            polled = int(out.decode().strip() or 0)
        else:
            await asyncio.sleep(seconds)
        window_end = time.monotonic()
        starts = [t for t in plc.engine.start_log if window_start <= t <= window_end]
        overruns = plc.engine.overruns - over0
    return period_errors(starts), overruns, polled


def period_errors(starts: list[float]) -> list[float]:
    return [abs((b - a) - 0.1) * 1000 for a, b in itertools.pairwise(starts)]


def machine_floor(seconds: float) -> list[float]:
    starts = []
    t0 = time.monotonic()
    for k in range(int(seconds / 0.1)):
        deadline = t0 + k * 0.1
        time.sleep(max(0.0, deadline - 0.0015 - time.monotonic()))
        while (now := time.monotonic()) < deadline:
            pass
        starts.append(now)
    return period_errors(starts)


def line(label: str, errs: list[float], extra: str = "") -> str:
    return (
        f"  {label:<32} |period error| median {median(errs):.3f} ms, "
        f"p99 {percentile(errs, 99):.3f} ms, max {max(errs):.3f} ms{extra}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--baseline-seconds", type=float, default=20.0)
    a = ap.parse_args(argv)
    pin(0)
    floor = machine_floor(a.baseline_seconds)
    base, base_over, _ = asyncio.run(run(a.baseline_seconds, 0))
    err, over, polled = asyncio.run(run(a.seconds, 16))
    print("bench 3: scan fidelity, 100 ms scans at speed 1")
    print(line(f"machine floor ({len(floor)} periods)", floor))
    print(line(f"PLC, no clients ({len(base)} scans)", base, f", overruns {base_over}"))
    print(
        line(
            f"PLC, 16 x 10 Hz ({len(err)} scans)", err, f", overruns {over}, {polled} reads served"
        )
    )
    ratio = percentile(err, 99) / max(percentile(floor, 99), 1e-6)
    print(
        f"  p99 with clients / machine floor p99: {ratio:.2f}; target p99 <= 2 ms and 0 overruns: "
        f"{'met' if percentile(err, 99) <= 2.0 and over == 0 else 'NOT met'}"
    )
    return 0 if percentile(err, 99) <= 2.0 and over == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
