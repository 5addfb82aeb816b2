"""N Modbus clients, each reading 40 registers at a fixed rate (a child process of bench 3)."""

from __future__ import annotations

import asyncio
import struct
import sys
import time


async def poller(
    port: int, hz: float, seconds: float, stats: list[int], ready: asyncio.Event, go: asyncio.Event
) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    stats[1] += 1
    if stats[1] == stats[2]:
        ready.set()
    await go.wait()
    period = 1.0 / hz
    start = time.monotonic()
    k = 0
    try:
        while (now := time.monotonic()) - start < seconds:
            k += 1
            writer.write(struct.pack(">HHHBBHH", k & 0xFFFF, 0, 6, 1, 3, 0x0040, 40))
            await asyncio.wait_for(reader.readexactly(89), timeout=5)
            stats[0] += 1
            await asyncio.sleep(max(0.0, start + k * period - time.monotonic()))
            del now
    finally:
        writer.close()


async def main(port: int, clients: int, hz: float, seconds: float) -> None:
    stats = [0, 0, clients]  # reads served, connected, to connect
    ready, go = asyncio.Event(), asyncio.Event()
    tasks = [
        asyncio.create_task(poller(port, hz, seconds, stats, ready, go)) for _ in range(clients)
    ]
    await asyncio.wait_for(ready.wait(), timeout=30)
    print("polling", flush=True)  # all connected: the measured window starts now
    go.set()
    await asyncio.gather(*tasks)
    print(stats[0], flush=True)


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])))
