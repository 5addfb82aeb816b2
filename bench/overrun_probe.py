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

With ``--trace`` (Linux, root) the kernel's own trace (ftrace) records the PLC's CPU meanwhile,
and the PLC marks each overrun in it (``plc-emulator serve --trace-marker``). Each overrun is
then put down to what the trace shows in the time the scan was late: another task ran on the
PLC's CPU, a device interrupt, the PLC asleep and woken late (the timer of an idle virtual CPU
fired late: the hypervisor), or the PLC the running task with no event at all in the guest for
most of the delay (its virtual CPU was not running: the hypervisor).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import itertools
import os
import re
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

from bench.common import free_port, process, soft_plc, steal_ms, wait_port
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


TRACEFS = Path("/sys/kernel/tracing")
EVENTS = (
    "sched:sched_switch", "sched:sched_wakeup", "irq:irq_handler_entry", "irq:softirq_entry",
    "irq_vectors:local_timer_entry", "irq_vectors:reschedule_entry",
    "irq_vectors:call_function_entry", "irq_vectors:call_function_single_entry",
    "workqueue:workqueue_execute_start",
)  # fmt: skip
MARK = "tanklab overrun"
_LINE = re.compile(r"\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+([\d.]+): (\w+): (.*)")


class Event(NamedTuple):
    t: float  # s, CLOCK_MONOTONIC (the trace's "mono" clock: the PLC's own clock)
    pid: int  # the task on the CPU when it happened
    name: str
    detail: str


def parse_trace(text: str) -> list[Event]:
    """The events of ftrace's ``trace`` file, in order."""
    out = []
    for line in text.splitlines():
        m = _LINE.match(line)
        if m and not line.startswith("#"):
            out.append(Event(float(m[4]), int(m[2]), m[5], m[6]))
    return out


def _field(detail: str, key: str) -> str | None:
    """``key``'s value in a trace event's ``key=value`` detail (None if it has none)."""
    m = re.search(rf"\b{key}=(\S+)", detail)
    return m[1] if m else None


def causes(events: list[Event], period_s: float) -> collections.Counter[str]:
    """What held the scan back, for each overrun the PLC marked in ``events``: the span from
    the deadline it missed (its marker says how late it was) to the marker, on the PLC's CPU."""
    out: collections.Counter[str] = collections.Counter()
    marks = [i for i, e in enumerate(events) if e.name == "tracing_mark_write" and MARK in e.detail]
    for i in marks:
        m = events[i]
        late = float(m.detail.rsplit("late_ms=", 1)[1]) / 1000.0
        plc, since = str(m.pid), m.t - late - period_s
        j = i
        while j > 0 and events[j - 1].t >= since:
            j -= 1
        span = events[max(j - 1, 0) : i + 1]  # from what was on the CPU when the scan fell due
        others = sorted({
            _field(e.detail, "next_comm") or "?" for e in span
            if e.name == "sched_switch" and _field(e.detail, "next_pid") not in (plc, "0")
        })  # fmt: skip
        if others:
            out[f"another task ran on the PLC's CPU ({', '.join(others)})"] += 1
            continue
        if any(e.name == "irq_handler_entry" for e in span):
            out["a device interrupt"] += 1
            continue
        gap, opener = max(((b.t - max(a.t, since), a) for a, b in itertools.pairwise(span)),
                          default=(0.0, m), key=lambda x: x[0])  # fmt: skip
        if gap < late / 2:  # no one silence makes up most of the delay
            out["unexplained"] += 1
        elif (
            opener.name == "sched_switch"
            and _field(opener.detail, "prev_pid") == plc
            and _field(opener.detail, "prev_state") == "S"
        ):
            out["asleep, woken late (the hypervisor ran the idle CPU late)"] += 1
        else:
            out["running, no guest event for most of the delay (the hypervisor)"] += 1
    return out


def buffer_kb(seconds: float) -> int:
    """A trace buffer that holds ``seconds`` of the PLC's CPU: about 4,000 events a second,
    32 bytes each, and a margin."""
    return int(seconds * 4000 * 32 / 1024) + 65536


def report(cpu: int, why: collections.Counter[str]) -> None:
    """Print the causes ``causes`` found, most frequent first."""
    print(f"  the kernel's trace of CPU {cpu}, every overrun marked since the PLC started "
          f"({sum(why.values())}):")  # fmt: skip
    for cause, k in why.most_common():
        print(f"    {k:5d}  {cause}")


class KernelTrace(NamedTuple):
    marker: Path  # where the PLC writes its overruns
    read: Callable[[], list[Event]]  # the events so far


@contextlib.contextmanager
def kernel_trace(cpu: int, buffer_kb: int) -> Iterator[KernelTrace]:
    """ftrace of ``cpu`` alone on the monotonic clock, its events recorded while inside. On
    the way out tracing is switched off and the CPU mask, clock and buffer size it found are
    put back (which empties the buffer: read it inside)."""
    if not (TRACEFS / "trace").exists():
        subprocess.run(["mount", "-t", "tracefs", "nodev", str(TRACEFS)], check=True)

    def put(name: str, value: str) -> None:
        (TRACEFS / name).write_text(value)

    def get(name: str) -> str:
        return (TRACEFS / name).read_text().strip()

    clock = re.search(r"\[(\w+)\]", get("trace_clock"))
    found = {"tracing_cpumask": get("tracing_cpumask"), "buffer_size_kb": get("buffer_size_kb"),
             "trace_clock": clock[1] if clock else "local"}  # fmt: skip
    put("tracing_on", "0")
    put("trace", "")
    put("tracing_cpumask", f"{1 << cpu:x}")
    put("trace_clock", "mono")
    put("buffer_size_kb", str(buffer_kb))
    put("set_event", "")
    fd = os.open(TRACEFS / "set_event", os.O_WRONLY | os.O_APPEND)  # one event a write
    try:
        for ev in EVENTS:
            os.write(fd, ev.encode())
    finally:
        os.close(fd)
    put("tracing_on", "1")
    try:
        yield KernelTrace(TRACEFS / "trace_marker", lambda: parse_trace(get("trace")))
    finally:
        put("tracing_on", "0")
        put("set_event", "")
        for name, value in found.items():  # an unused buffer reads "7 (expanded: 1408)"
            expanded = re.search(r"expanded: (\d+)", value)
            put(name, expanded[1] if expanded else value.split()[0])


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
    ap.add_argument(
        "--trace", action="store_true", help="put each overrun down to its cause (ftrace; root)"
    )
    a = ap.parse_args(argv)
    if a.trace and not os.access(TRACEFS.parent, os.W_OK):
        ap.error("--trace needs root (the kernel's trace, /sys/kernel/tracing)")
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
    why = None
    try:
        with contextlib.ExitStack() as traced:
            if a.trace:
                kt = traced.enter_context(kernel_trace(plc_cpu, buffer_kb(secs)))
                rt += ["--trace-marker", str(kt.marker)]
            with contextlib.ExitStack() as stack:
                stack.enter_context(process(soft_plc(port, a.speed, *rt), cpu=plc_cpu))
                wait_port(port)
                for args in loads:
                    stack.enter_context(process(args, cpu=load_cpu))
                time.sleep(5)  # the loads connected and started
                bins = asyncio.run(sample(port, plc_cpu, secs))
            if a.trace:  # the PLC stopped, the trace not yet put away
                why = causes(kt.read(), 0.1 / a.speed)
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
    if why is not None:
        report(plc_cpu, why)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
