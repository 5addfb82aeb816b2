"""Soak: the lab trains for a long stretch of wall time while many clients poll the PLC.

    python -m bench.soak [--minutes 30] [--clients 64] [--hz 10] [--speed 50] [--out out/soak]
                         [--trace]

``tanklab lab`` runs (training without an end, no evaluation) while ``bench.pollers`` keeps
``--clients`` Modbus clients reading 40 registers at ``--hz`` each. After a warm-up minute the
RSS and open file descriptors of every part are taken, again each minute, and at the end.
Reported, with the targets of issue 12:

- growth of RSS and of open descriptors per part, end against start (target < 10 %);
- rows the HMI recorded against the level-loop samples the PLC scanned in that span
  (target 100 %), and the polls served against those asked for;
- the PLC's overruns (``lab.overruns``, target 0) and any part's restarts.

With ``--trace`` (Linux, root) the kernel's trace records the PLC's CPU for the whole run, the
PLC marks each overrun in it, and each overrun is put down to its cause as
``bench.overrun_probe --trace`` does (another task, a device interrupt, asleep and woken late,
or running with no guest event: the hypervisor).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from bench.common import ROOT, free_port, median, steal_ms
from bench.overrun_probe import TRACEFS, buffer_kb, causes, kernel_trace, report
from tanklab.parts import plc_core

PARTS = ("plc", "dashboard", "agent", "hmi")


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def scheduler(pid: int) -> str:
    """The scheduling policy (and real-time priority) of process ``pid``."""
    try:
        pol = os.sched_getscheduler(pid)
        prio = os.sched_getparam(pid).sched_priority
    except OSError:
        return "unknown"
    return f"SCHED_FIFO {prio}" if pol == os.SCHED_FIFO else "normal"


def snapshot(out: Path) -> dict[str, dict[str, int]]:
    parts = json.loads((out / "parts.json").read_text())
    snap = {}
    for name in PARTS:
        pid = int(parts[name]["pid"])
        try:
            snap[name] = {"pid": pid, "rss_kib": rss_kib(pid), "fds": fds(pid),
                          "restarts": int(parts[name]["restarts"])}  # fmt: skip
        except FileNotFoundError:
            snap[name] = {"pid": pid, "rss_kib": 0, "fds": 0, "restarts": -1}
    return snap


async def plc_counters(port: int) -> dict[str, float]:
    from hmi_client.config import PlcConnection
    from hmi_client.tags import TagClient

    async with TagClient(PlcConnection(port=port, timeout_s=5)) as plc:
        return await plc.read("lab.overruns", "plant.scan_count", "lab.scan_max_ms")


def samples_and_rows(data_dir: Path, every: int) -> tuple[int, int]:
    """(level-loop samples the PLC scanned while the HMI recorded, rows recorded)."""
    from hmi_client import data

    rows = data.read_rows(data_dir)
    scanned = 0
    runs: dict[int, list[int]] = {}
    for r in rows:
        runs.setdefault(r.plc_run, []).append(r.scan)
    for scans in runs.values():
        scanned += (max(scans) - min(scans)) // every + 1
    return scanned, len(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--clients", type=int, default=64)
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--speed", type=float, default=50.0)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "soak")
    ap.add_argument(
        "--lab-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="an extra flag for tanklab lab (repeatable), e.g. --lab-arg=--plc-realtime=0",
    )
    ap.add_argument(
        "--trace", action="store_true", help="put each overrun down to its cause (ftrace; root)"
    )
    args = ap.parse_args(argv)
    if args.trace and not os.access(TRACEFS.parent, os.W_OK):
        ap.error("--trace needs root (the kernel's trace, /sys/kernel/tracing)")
    with contextlib.ExitStack() as traced:
        env = dict(os.environ)
        kt = None
        if args.trace:
            core = plc_core()
            cpu = min(core[0]) if core else 0
            # the warm-up until training starts, then the soak
            kt = traced.enter_context(kernel_trace(cpu, buffer_kb((args.minutes + 2) * 60)))
            env["TANKLAB_PLC_TRACE_MARKER"] = str(kt.marker)
        rc = soak(args, env)
        if kt is not None:  # every part has stopped; the trace is not yet put away
            report(cpu, causes(kt.read(), 0.1 / args.speed))
    return rc


def soak(args: argparse.Namespace, env: dict[str, str]) -> int:
    out: Path = args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    port = free_port()
    started = time.time()
    lab = subprocess.Popen(
        [sys.executable, "-m", "tanklab.cli", "lab", "--speed", f"{args.speed:g}",
         "--episodes", "1000", "--no-evaluate", "--out", str(out), "--overwrite",
         "--plc-port", str(port), "--http-port", "0", *args.lab_arg],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(out.parent / "soak-lab.log", "w"),  # noqa: SIM115
        env=env,
    )  # fmt: skip
    procs: list[subprocess.Popen[str]] = []
    try:
        return measure(args, port, lab, procs, started)
    finally:  # whatever happened, no part of the lab and no poller outlives the soak
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
        if lab.poll() is None:
            lab.send_signal(signal.SIGINT)
            try:
                lab.wait(timeout=120)
            except subprocess.TimeoutExpired:
                lab.kill()
                lab.wait(timeout=30)


def measure(
    args: argparse.Namespace,
    port: int,
    lab: subprocess.Popen[bytes],
    procs: list[subprocess.Popen[str]],
    started: float,
) -> int:
    out: Path = args.out
    history = out / "data" / "agent" / "gains.csv"
    deadline = time.monotonic() + 180

    def training() -> bool:  # this lab's history: a previous run's in --out is not replaced yet
        with contextlib.suppress(FileNotFoundError):
            return history.stat().st_mtime >= started
        return False

    while not training():
        if lab.poll() is not None or time.monotonic() > deadline:
            print("soak: the lab did not start training; see", out.parent / "soak-lab.log")
            return 1
        time.sleep(0.5)
    seconds = args.minutes * 60
    pollers = subprocess.Popen(
        [sys.executable, "-m", "bench.pollers", str(port), str(args.clients), f"{args.hz:g}",
         f"{seconds:g}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    procs.append(pollers)
    # the PLC's clients are other machines: here they share the lab's other CPUs, not the PLC's
    core = plc_core()
    if core is not None:
        os.sched_setaffinity(pollers.pid, core[1])
    assert pollers.stdout is not None
    if pollers.stdout.readline().strip() != "polling":
        print(f"soak: the {args.clients} pollers did not all connect to the PLC")
        return 1
    t0 = time.monotonic()
    time.sleep(min(60.0, seconds / 4))  # warm-up: imports, first episodes, caches
    start = snapshot(out)
    policy = scheduler(start["plc"]["pid"])
    plc_cpus = core[0] if core else frozenset(os.sched_getaffinity(0))
    steal0 = steal_ms(plc_cpus)
    c0 = asyncio.run(plc_counters(port))
    trace = []
    while time.monotonic() - t0 < seconds - 1:
        time.sleep(min(60.0, max(0.0, seconds - 1 - (time.monotonic() - t0))))
        snap = snapshot(out)
        trace.append(snap)
        print(
            f"  {((time.monotonic() - t0) / 60):5.1f} min  "
            + "  ".join(
                f"{n} {s['rss_kib'] / 1024:.0f} MiB/{s['fds']} fd" for n, s in snap.items()
            ),
            flush=True,
        )
    end = snapshot(out)
    c1 = asyncio.run(plc_counters(port))
    stolen = steal_ms(plc_cpus) - steal0
    served = int(pollers.communicate(timeout=120)[0].strip().splitlines()[-1])
    lab.send_signal(signal.SIGINT)
    lab.wait(timeout=120)
    scanned, rows = samples_and_rows(out / "data", every=10)
    asked = int(args.clients * args.hz * seconds)
    episodes = len(history.read_text().splitlines()) - 1
    where = (
        f"the PLC on CPU {sorted(core[0])}, the other parts and the clients on {sorted(core[1])}"
        if core
        else "every part and the clients on every CPU"
    ) + f"; the PLC's scheduler {policy}"
    print(
        f"soak: {args.minutes:g} min of training at speed {args.speed:g} with {args.clients} "
        f"clients at {args.hz:g} Hz; {episodes} episodes; {where}"
    )
    print(
        f"  {'part':<10} {'RSS start':>10} {'RSS end':>10} {'growth':>8} {'fds':>9} {'growth':>8}"
    )
    worst = 0.0
    for name in PARTS:
        a, b = start[name], end[name]
        g_rss = 100.0 * (b["rss_kib"] - a["rss_kib"]) / max(1, a["rss_kib"])
        g_fd = 100.0 * (b["fds"] - a["fds"]) / max(1, a["fds"])
        worst = max(worst, g_rss, g_fd)
        print(
            f"  {name:<10} {a['rss_kib'] / 1024:8.1f} M {b['rss_kib'] / 1024:8.1f} M {g_rss:7.1f}% "
            f"{a['fds']:4d}->{b['fds']:<4d} {g_fd:7.1f}%"
        )
    med = {n: median([s[n]["rss_kib"] / 1024 for s in trace]) for n in PARTS} if trace else {}
    print(f"  median RSS over the run (MiB): {', '.join(f'{n} {v:.0f}' for n, v in med.items())}")
    print(
        f"  rows recorded {rows} of {scanned} samples scanned ({100.0 * rows / max(1, scanned):.2f} %)"
    )
    print(f"  polls served {served} of {asked} asked ({100.0 * served / max(1, asked):.2f} %)")
    print(
        f"  overruns {int(c1['lab.overruns'] - c0['lab.overruns'])} in the measured span "
        f"({int(c1['lab.overruns'])} since start); longest scan {c1['lab.scan_max_ms']:.1f} ms; "
        f"restarts {sum(max(0, end[n]['restarts']) for n in PARTS)}"
    )
    print(
        f"  steal on the PLC's CPU {sorted(plc_cpus)} in the span: {stolen:.0f} ms (the hypervisor's)"
    )
    ok = worst < 10.0 and rows == scanned and c1["lab.overruns"] == c0["lab.overruns"]
    print(f"  targets (growth < 10 %, 100 % of samples, 0 overruns): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
