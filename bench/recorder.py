"""Benchmark 4: the recorder at speed 50 for 10 minutes of plant time.

The soft-PLC runs as its own process (free running, speed 50); the recorder polls it at its
default rate (twice the level-loop sample rate) and records every sample it sees. Reported:
share of level-loop samples captured (target 100 %, zero gaps) and the HMI's CPU seconds per
1,000 rows, against a baseline in the same run: a bare loop of the same reads at the same rate
that records nothing (what polling alone costs).
Usage: python bench/recorder.py [--plant-s 600] [--speed 50]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

from bench.common import free_port, pin, process, soft_plc, wait_port
from hmi_client import data
from hmi_client.config import PlcConnection
from hmi_client.recorder import SAMPLE_TAGS, Recorder
from hmi_client.tags import TagClient


async def record(port: int, seconds: float, out: Path) -> tuple[Recorder, float, float]:
    rec = Recorder(TagClient(PlcConnection(port=port)), out)
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(seconds, stop.set)
    c0, t0 = time.process_time(), time.perf_counter()
    await rec.run(stop)
    return rec, time.process_time() - c0, time.perf_counter() - t0


async def bare_poll(port: int, seconds: float, rate_hz: float) -> tuple[int, float]:
    async with TagClient(PlcConnection(port=port)) as c:
        n = 0
        c0 = time.process_time()
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            await c.read(*SAMPLE_TAGS)
            n += 1
            await asyncio.sleep(max(0.0, start + n / rate_hz - time.monotonic()))
        return n, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--plant-s", type=float, default=600.0)
    ap.add_argument("--speed", type=float, default=50.0)
    a = ap.parse_args(argv)
    pin(1)
    seconds = a.plant_s / a.speed
    port = free_port()
    with (
        process(soft_plc(port, a.speed), cpu=0),
        tempfile.TemporaryDirectory() as tmp,
    ):
        wait_port(port)
        time.sleep(0.5)
        rec, cpu, wall = asyncio.run(record(port, seconds, Path(tmp)))
        rows = data.read_rows(Path(tmp))
        polls, base_cpu = asyncio.run(bare_poll(port, seconds, 2 * a.speed))
    scans = [r.scan for r in rows]
    expected = (scans[-1] - scans[0]) // 10 + 1
    captured = len(rows) / expected
    per_1000 = cpu / len(rows) * 1000
    base_per_1000 = base_cpu / polls * 1000 * (polls / len(rows))  # same wall time, same poll rate
    print(
        f"bench 4: recorder at speed {a.speed:g} for {a.plant_s:g} s of plant time ({wall:.1f} s wall)"
    )
    print(
        f"  rows {len(rows)} of {expected} level-loop samples: {100 * captured:.2f} % captured, "
        f"{rec.stats.gaps} gaps, {rec.stats.missed} missed, {rec.stats.duplicates} duplicate reads skipped"
    )
    print(
        f"  HMI CPU {cpu:.2f} s = {per_1000:.3f} CPU s per 1,000 rows; bare polling at the same rate "
        f"{base_per_1000:.3f} s; ratio {per_1000 / base_per_1000:.2f}"
    )
    return 0 if captured == 1.0 and rec.stats.gaps == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
