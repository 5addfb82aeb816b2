"""Where do a paced soft-PLC's overruns come from? The PLC alone, and the lab's loads one by one.

    python -m bench.overrun_probe [--minutes 5] [--speed 50] [--pollers 64] [--fsync-mb 10]
                                  [--burst-s 1.4] [--every-s 7]

A soft-PLC at ``--speed`` on the CPU ``tanklab lab`` gives it (``tanklab.parts.plc_core``; under
SCHED_FIFO 50 where the OS allows it, as the lab runs it), and on another CPU only the loads
asked for: ``--pollers`` Modbus clients reading 40
registers at 10 Hz (``bench.pollers``), a ``--fsync-mb`` MB file written and fsynced every
``--every-s`` (the agent's checkpoint), a ``--burst-s`` one-thread torch burst every
``--every-s`` (the agent's updates). Every 100 ms it reads ``lab.overruns`` over Modbus and the
hypervisor's steal on the PLC's CPU (``/proc/stat``), and reports both, and how many overruns
fell in or next to a 100 ms bin with steal. ``bench.soak`` runs the whole lab instead.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import time
from pathlib import Path

from bench.common import free_port, process, soft_plc, wait_port
from bench.soak import steal_ms
from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient
from tanklab.parts import plc_core, realtime_allowed

FSYNC = """import os, sys, time
b = os.urandom(int(float(sys.argv[1]) * 2**20))
while True:
    with open(sys.argv[2], "wb") as f:
        f.write(b); f.flush(); os.fsync(f.fileno())
    time.sleep(float(sys.argv[3]))
"""
BURST = """import sys, time, torch
torch.set_num_threads(1)
a = torch.randn(256, 256)
while True:
    t = time.monotonic()
    while time.monotonic() - t < float(sys.argv[1]):
        a @ a
    time.sleep(float(sys.argv[2]))
"""


async def sample(port: int, cpu: int, seconds: float) -> list[tuple[int, float]]:
    """Every 100 ms for ``seconds``: the overruns since the last sample and the steal on
    ``cpu`` (ms) since then, one HMI tag client held open throughout."""
    async with TagClient(PlcConnection(port=port, timeout_s=5)) as plc:

        async def overruns() -> int:
            return int((await plc.read("lab.overruns"))["lab.overruns"])

        prev_o, prev_s = await overruns(), steal_ms({cpu})
        bins: list[tuple[int, float]] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await asyncio.sleep(0.1)
            o, s = await overruns(), steal_ms({cpu})
            bins.append((o - prev_o, s - prev_s))
            prev_o, prev_s = o, s
        return bins


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--speed", type=float, default=50.0)
    ap.add_argument("--pollers", type=int, default=64, help="Modbus clients at 10 Hz (0: none)")
    ap.add_argument("--fsync-mb", type=float, default=0.0, help="MB written and fsynced (0: none)")
    ap.add_argument("--burst-s", type=float, default=0.0, help="s of torch work (0: none)")
    ap.add_argument("--every-s", type=float, default=7.0, help="period of the fsync and burst")
    a = ap.parse_args(argv)
    core = plc_core()
    plc_cpu, load_cpu = (min(core[0]), min(core[1])) if core else (0, 0)
    port = free_port()
    rt = ["--realtime", "50"] if realtime_allowed(50) else []
    secs = 60 * a.minutes
    scratch = Path(f"/tmp/overrun_probe.{os.getpid()}.bin")
    loads = []
    if a.pollers:
        loads.append(["-m", "bench.pollers", str(port), str(a.pollers), "10", str(secs + 15)])
    if a.fsync_mb:
        loads.append(["-c", FSYNC, str(a.fsync_mb), str(scratch), str(a.every_s)])
    if a.burst_s:
        loads.append(["-c", BURST, str(a.burst_s), str(a.every_s - a.burst_s)])
    try:
        with contextlib.ExitStack() as stack:
            stack.enter_context(process(soft_plc(port, a.speed, *rt), cpu=plc_cpu))
            wait_port(port)
            for args in loads:
                stack.enter_context(process(args, cpu=load_cpu))
            time.sleep(5)  # the loads connected and started
            bins = asyncio.run(sample(port, plc_cpu, secs))
    finally:
        scratch.unlink(missing_ok=True)
    n = len(bins)
    over = sum(b[0] for b in bins)
    stolen = [i for i, b in enumerate(bins) if b[1] > 0]
    near = sum(b[0] for i, b in enumerate(bins) if b[0] and any(abs(i - j) <= 1 for j in stolen))
    sched = "SCHED_FIFO 50" if rt else "the normal scheduler"
    print(
        f"overrun probe: {a.minutes:g} min at speed {a.speed:g}, the PLC alone on CPU {plc_cpu} "
        f"({sched}); on CPU {load_cpu}: {a.pollers} pollers at 10 Hz, fsync {a.fsync_mb:g} MB and "
        f"burst {a.burst_s:g} s every {a.every_s:g} s"
    )
    print(
        f"  overruns {over} in {n} bins of 100 ms; steal on CPU {plc_cpu} "
        f"{sum(b[1] for b in bins):.0f} ms, in {len(stolen)} bins; overruns in or next to a bin "
        f"with steal: {near}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
