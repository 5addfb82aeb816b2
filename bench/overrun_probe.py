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
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

from bench.common import ROOT, free_port, soft_plc, wait_port
from bench.soak import steal_ms
from hc900 import builtin_map, decode_value
from tanklab.parts import plc_core, realtime_allowed

_CORE = plc_core()
PLC_CPU, LOAD_CPU = (min(_CORE[0]), min(_CORE[1])) if _CORE else (0, 0)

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


def read_overruns(sock: socket.socket, tid: int) -> int:
    """``lab.overruns`` by one Modbus/TCP read (fc 03) on an open connection."""
    tag = builtin_map()["lab.overruns"]
    sock.sendall(struct.pack(">HHHBBHH", tid & 0xFFFF, 0, 6, 1, 3, tag.address, tag.words))
    want, buf = 9 + 2 * tag.words, b""
    while len(buf) < want:
        chunk = sock.recv(want - len(buf))
        if not chunk:
            raise ConnectionError("the PLC closed the connection")
        buf += chunk
    words = list(struct.unpack(f">{tag.words}H", buf[9:]))
    return int(decode_value(words, tag.type))


def connect(port: int) -> socket.socket:
    """A Modbus/TCP connection to the PLC, every wait on it bounded (5 s)."""
    return socket.create_connection(("127.0.0.1", port), timeout=5)


def on_cpu(cpu: int, args: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        ["taskset", "-c", str(cpu), sys.executable, *args],
        cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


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
    port = free_port()
    rt = ["--realtime", "50"] if realtime_allowed(50) else []
    loads: list[subprocess.Popen[bytes]] = []
    plc = on_cpu(PLC_CPU, soft_plc(port, a.speed, *rt))
    scratch = Path(f"/tmp/overrun_probe.{os.getpid()}.bin")
    try:
        wait_port(port)
        with connect(port) as sock:
            secs = 60 * a.minutes
            if a.pollers:
                loads.append(
                    on_cpu(
                        LOAD_CPU,
                        ["-m", "bench.pollers", str(port), str(a.pollers), "10", str(secs + 15)],
                    )
                )
            if a.fsync_mb:
                loads.append(
                    on_cpu(LOAD_CPU, ["-c", FSYNC, str(a.fsync_mb), str(scratch), str(a.every_s)])
                )
            if a.burst_s:
                loads.append(
                    on_cpu(LOAD_CPU, ["-c", BURST, str(a.burst_s), str(a.every_s - a.burst_s)])
                )
            time.sleep(5)  # the loads connected and started
            tid = 0
            prev_o, prev_s = read_overruns(sock, tid), steal_ms({PLC_CPU})
            bins: list[tuple[int, float]] = []
            end = time.monotonic() + secs
            while time.monotonic() < end:
                time.sleep(0.1)
                tid += 1
                o, s = read_overruns(sock, tid), steal_ms({PLC_CPU})
                bins.append((o - prev_o, s - prev_s))
                prev_o, prev_s = o, s
    finally:
        for p in (*loads, plc):
            p.terminate()
        for p in (*loads, plc):
            p.wait(10)
        scratch.unlink(missing_ok=True)
    n = len(bins)
    over = sum(b[0] for b in bins)
    stolen = [i for i, b in enumerate(bins) if b[1] > 0]
    near = sum(b[0] for i, b in enumerate(bins) if b[0] and any(abs(i - j) <= 1 for j in stolen))
    sched = "SCHED_FIFO 50" if rt else "the normal scheduler"
    print(
        f"overrun probe: {a.minutes:g} min at speed {a.speed:g}, the PLC alone on CPU {PLC_CPU} "
        f"({sched}); on CPU {LOAD_CPU}: {a.pollers} pollers at 10 Hz, fsync {a.fsync_mb:g} MB and "
        f"burst {a.burst_s:g} s every {a.every_s:g} s"
    )
    print(
        f"  overruns {over} in {n} bins of 100 ms; steal on CPU {PLC_CPU} "
        f"{sum(b[1] for b in bins):.0f} ms, in {len(stolen)} bins; overruns in or next to a bin "
        f"with steal: {near}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
