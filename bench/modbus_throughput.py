"""Benchmark 2: Modbus/TCP throughput and latency of 40-register reads (FC03).

The soft-PLC (scanning at speed 1) against a bare pymodbus server (bench/bare_server.py) in the
same run, one and eight concurrent clients. Server and client share one CPU (on a 2-core
machine two servers otherwise differ by up to 2x from run to run); rounds alternate which server
goes first; the ratios quoted are medians over the rounds.
Targets: emulator >= 0.9 of bare pymodbus's requests/s, p99 latency within 1.2x.
Usage: python bench/modbus_throughput.py [--rounds 5] [--requests 3000]
"""

from __future__ import annotations

import argparse
import asyncio
import struct
import sys
import time

from bench.common import free_port, median, percentile, pin, process, soft_plc, wait_port

CPU = 1
REQUEST = struct.pack(">BHH", 3, 0x0040, 40)
REPLY_LEN = 7 + 2 + 80


async def client(port: int, n: int, lat: list[float]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        for tid in range(1, n + 1):
            t = time.perf_counter()
            writer.write(struct.pack(">HHHB", tid & 0xFFFF, 0, len(REQUEST) + 1, 1) + REQUEST)
            reply = await asyncio.wait_for(reader.readexactly(REPLY_LEN), timeout=10)
            lat.append(time.perf_counter() - t)
            if reply[7] != 3:
                raise RuntimeError(f"exception reply {reply.hex()}")
    finally:
        writer.close()
        await writer.wait_closed()


async def load(port: int, clients: int, total: int) -> tuple[float, float]:
    """Requests/s and p99 latency (ms) of ``total`` requests spread over ``clients``."""
    await asyncio.gather(*(client(port, 100, []) for _ in range(clients)))  # warm-up
    lat: list[float] = []
    t = time.perf_counter()
    await asyncio.gather(*(client(port, total // clients, lat) for _ in range(clients)))
    return len(lat) / (time.perf_counter() - t), percentile(lat, 99) * 1000


def measure(kind: str, clients: int, total: int) -> tuple[float, float]:
    port = free_port()
    args = ["bench/bare_server.py", str(port)] if kind == "bare" else soft_plc(port, 1)
    with process(args, cpu=CPU):
        wait_port(port)
        time.sleep(0.5)
        return asyncio.run(load(port, clients, total))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--requests", type=int, default=3000)
    a = ap.parse_args(argv)
    pin(CPU)
    print(
        "bench 2: FC03 40-register reads, server and client on one CPU, "
        "emulator scanning at speed 1"
    )
    ok = True
    for clients in (1, 8):
        rows: dict[str, list[tuple[float, float]]] = {"emu": [], "bare": []}
        thr, p99 = [], []
        for r in range(a.rounds):
            order = ("emu", "bare") if r % 2 == 0 else ("bare", "emu")
            got = {kind: measure(kind, clients, a.requests) for kind in order}
            for kind in order:
                rows[kind].append(got[kind])
            thr.append(got["emu"][0] / got["bare"][0])
            p99.append(got["emu"][1] / got["bare"][1])
        e_rps = median([x[0] for x in rows["emu"]])
        b_rps = median([x[0] for x in rows["bare"]])
        e_p99 = median([x[1] for x in rows["emu"]])
        b_p99 = median([x[1] for x in rows["bare"]])
        print(
            f"  {clients} client(s): emulator {e_rps:7.0f} req/s p99 {e_p99:6.2f} ms | "
            f"bare pymodbus {b_rps:7.0f} req/s p99 {b_p99:6.2f} ms"
        )
        print(
            f"      median ratios over {a.rounds} rounds: throughput {median(thr):.3f} "
            "(target >= 0.9), "
            f"p99 {median(p99):.3f} (target <= 1.2)"
        )
        ok = ok and median(thr) >= 0.9 and median(p99) <= 1.2
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
