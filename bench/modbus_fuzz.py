"""Fuzz the soft-PLC's Modbus/TCP port and check every answer against the HC900's rules.

    python -m bench.modbus_fuzz [--frames 100000] [--connections 8] [--seed 0]

Seeded frames on several connections at once, mixing: well-formed requests of every
function code the HC900 has (with random and in-range values, near and far from the mapped
areas), random function codes, truncated PDUs, foreign unit ids, frames torn into pieces,
several frames in one segment, and bad MBAP headers. Each answer must carry its request's
transaction id, unit and function code (or the code with 0x80 and an exception of 01, 02, 03
or 0B as the rules say); a bad header must close that connection and nothing else. No read
may wait longer than ``TIMEOUT_S``. Afterwards the PLC must still scan and every tag must
be inside its declared range.

The suite runs 10,000 frames of it (``tests/plc_emulator/test_fuzz.py``); this entry point
runs 100,000 against a soft-PLC process and prints frames per second against a baseline of
plain reads in the same process.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import random
import struct
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

from hc900 import FloatFormat, RegisterMap, builtin_map, encode_value
from hc900.registers import Access, DataType, Table

TIMEOUT_S = 5.0
UNIT = 1
SUPPORTED = (1, 2, 3, 4, 5, 6, 8, 16, 17)
HC900_CODES = {1, 2, 3}  # what an HC900 answers a request with; 04 would be our crash


@dataclass
class Expect:
    tid: int
    unit: int
    fc: int
    rule: str  # "answer" (a response or 01/02/03), "03", "01", "0B"
    what: str
    count: int = 0  # registers or bits a read asks for


@dataclass
class FuzzReport:
    frames: int = 0
    answers: int = 0
    closed_on_bad_header: int = 0
    kinds: Counter[str] = field(default_factory=Counter)
    outcomes: Counter[str] = field(default_factory=Counter)
    mismatches: list[str] = field(default_factory=list)
    slowest_s: float = 0.0

    def merge(self, other: FuzzReport) -> None:
        self.frames += other.frames
        self.answers += other.answers
        self.closed_on_bad_header += other.closed_on_bad_header
        self.kinds.update(other.kinds)
        self.outcomes.update(other.outcomes)
        self.mismatches += other.mismatches
        self.slowest_s = max(self.slowest_s, other.slowest_s)


class _Frames:
    """The generator of requests: a seeded RNG and the register map to aim at."""

    def __init__(self, rng: random.Random, regmap: RegisterMap) -> None:
        self.rng = rng
        self.areas = [(a.table, a.start, a.end) for a in regmap.areas]
        self.writable = [t for t in regmap if t.access is Access.RW and t.table is Table.HOLDING]

    def address(self, table: Table | None = None) -> int:
        r = self.rng
        near = [a for a in self.areas if table is None or a[0] is table]
        if near and r.random() < 0.7:
            _, lo, hi = r.choice(near)
            return max(0, min(0xFFFF, r.randint(lo - 4, hi + 4)))
        return r.randint(0, 0xFFFF)

    def count(self, most: int) -> int:
        r = self.rng
        return r.choice([r.randint(1, 4), r.randint(1, most), 0, most + 1, r.randint(0, 0xFFFF)])

    def request(self) -> tuple[bytes, str, int]:
        """(PDU, what, registers or bits asked for) of a well-framed request."""
        r = self.rng
        fc = r.choice([*SUPPORTED, 3, 3, 16, 16, 6, r.randint(0, 255)])
        if fc in (1, 2):
            n = self.count(2040)
            table = Table.COIL if fc == 1 else Table.DISCRETE
            return struct.pack(">BHH", fc, self.address(table), n), f"fc{fc:02d} read", n
        if fc in (3, 4):
            n = self.count(127)
            table = Table.HOLDING if fc == 3 else Table.INPUT
            return struct.pack(">BHH", fc, self.address(table), n), f"fc{fc:02d} read", n
        if fc == 5:
            value = r.choice([0xFF00, 0x0000, 0xFFFF, r.randint(0, 0xFFFF)])
            return struct.pack(">BHH", 5, self.address(Table.COIL), value), "fc05", 0
        if fc == 6:
            return struct.pack(">BHH", 6, self.address(), r.randint(0, 0xFFFF)), "fc06", 0
        if fc == 16:
            if self.writable and r.random() < 0.5:  # a value the tag may well accept
                tag = r.choice(self.writable)
                lo = tag.lo if math.isfinite(tag.lo) else -1e6
                hi = tag.hi if math.isfinite(tag.hi) else 1e6
                value = r.uniform(lo, hi) if tag.type is DataType.FLOAT32 else r.randint(0, 3)
                if tag.type in (DataType.UINT16, DataType.UINT32):
                    value = float(min(int(value), int(min(hi, 2**32 - 1))))
                words = encode_value(value, tag.type, FloatFormat.FP_B)
                head = struct.pack(">BHHB", 16, tag.address, len(words), 2 * len(words))
                return head + b"".join(w.to_bytes(2, "big") for w in words), "fc16 tag", 0
            n = r.choice([1, 2, 2, 4, r.randint(0, 130)])
            byte_count = 2 * n if r.random() < 0.9 else r.randint(0, 255)
            data = bytes(r.randint(0, 255) for _ in range(min(2 * n, 246)))  # PDU <= 253
            return struct.pack(">BHHB", 16, self.address(), n, byte_count & 0xFF) + data, "fc16", 0
        if fc == 8:
            sub = r.choice([0, 0, r.randint(0, 0xFFFF)])
            data = bytes(r.randint(0, 255) for _ in range(r.randint(0, 8)))
            return struct.pack(">BH", 8, sub) + data, "fc08", 0
        if fc == 17:
            return bytes([17]), "fc17", 0
        data = bytes(r.randint(0, 255) for _ in range(r.randint(0, 12)))
        return bytes([fc]) + data, f"fc{fc:02X} other", 0

    def truncated(self) -> tuple[bytes, str, int]:
        """A request of a function whose fields are fixed, cut short of them."""
        r = self.rng
        fc = r.choice([1, 2, 3, 4, 5, 6, 8, 16])
        need = {8: 2, 16: 5}.get(fc, 4)
        return (
            bytes([fc]) + bytes(r.randint(0, 255) for _ in range(r.randint(0, need - 1))),
            (f"fc{fc:02d} truncated"),
            0,
        )


def _frame(tid: int, unit: int, pdu: bytes) -> bytes:
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


def _rule(pdu: bytes) -> str:
    return "answer" if pdu[0] in SUPPORTED else "01"  # 0 and 0x80 up are not in it


class _Link:
    def __init__(self, port: int, host: str) -> None:
        self.port, self.host = port, host
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        self.reader, self.writer = await asyncio.wait_for(
            asyncio.open_connection(self.host, self.port), TIMEOUT_S
        )

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(ConnectionError, TimeoutError):
                await asyncio.wait_for(self.writer.wait_closed(), TIMEOUT_S)
            self.reader = self.writer = None

    async def send(self, *pieces: bytes) -> None:
        assert self.writer is not None
        for i, piece in enumerate(pieces):
            self.writer.write(piece)
            await self.writer.drain()
            if i < len(pieces) - 1:
                await asyncio.sleep(0.002)  # a torn frame: the rest in its own segment

    async def answer(self) -> tuple[int, int, bytes]:
        """(transaction id, unit, PDU) of the next answer."""
        assert self.reader is not None
        head = await asyncio.wait_for(self.reader.readexactly(7), TIMEOUT_S)
        tid, proto, length, unit = struct.unpack(">HHHB", head)
        if proto != 0 or length < 2:
            raise AssertionError(f"bad MBAP header in an answer: {head.hex()}")
        return tid, unit, await asyncio.wait_for(self.reader.readexactly(length - 1), TIMEOUT_S)


def _check(e: Expect, tid: int, unit: int, pdu: bytes) -> str | None:
    if (tid, unit) != (e.tid, e.unit):
        return f"{e.what}: answer for tid {tid} unit {unit}, asked tid {e.tid} unit {e.unit}"
    fc = pdu[0]
    if fc == e.fc and fc < 0x80 and e.rule == "answer":
        if e.fc in (3, 4) and (len(pdu) < 2 or pdu[1] != 2 * e.count or len(pdu) != 2 + pdu[1]):
            return f"{e.what}: read answer of {len(pdu)} bytes for {e.count} registers"
        return None
    if fc != (e.fc | 0x80) or len(pdu) != 2:
        return f"{e.what}: answered function code {fc:#04x} ({pdu.hex()}) to {e.fc:#04x}"
    code = pdu[1]
    if e.rule == "answer" and code in HC900_CODES:
        return None
    if e.rule in ("01", "03", "0B") and code == int(e.rule, 16):
        return None
    return f"{e.what}: exception {code:02X}, expected {e.rule}"


async def _one_connection(
    port: int, host: str, seed: int, frames: int, regmap: RegisterMap
) -> FuzzReport:
    rng = random.Random(seed)
    gen = _Frames(rng, regmap)
    rep = FuzzReport()
    link = _Link(port, host)
    await link.open()
    tid = rng.randint(0, 0xFFFF)
    try:
        while rep.frames < frames:
            kind = rng.choices(
                ["request", "truncated", "foreign", "torn", "pipelined", "bad_header"],
                weights=[50, 12, 8, 10, 15, 5],
            )[0]
            rep.kinds[kind] += 1
            if kind == "bad_header":
                pdu, _, _ = gen.request()
                bad = bytearray(_frame(tid, UNIT, pdu))
                if rng.random() < 0.5:
                    bad[2:4] = rng.randint(1, 0xFFFF).to_bytes(2, "big")  # protocol id
                else:
                    bad[4:6] = rng.choice([0, 1, rng.randint(256, 0xFFFF)]).to_bytes(2, "big")
                rep.frames += 1
                t0 = time.monotonic()
                await link.send(bytes(bad))
                assert link.reader is not None
                try:
                    tail = await asyncio.wait_for(link.reader.read(), TIMEOUT_S)
                except ConnectionError:
                    tail = b""
                rep.slowest_s = max(rep.slowest_s, time.monotonic() - t0)
                if tail:
                    rep.mismatches.append(
                        f"bad header {bytes(bad[:8]).hex()}: answered {tail.hex()}"
                    )
                rep.closed_on_bad_header += 1
                await link.close()
                await link.open()
                continue
            batch = {"pipelined": rng.randint(2, 5), "torn": rng.randint(1, 3)}.get(kind, 1)
            expects, data = [], b""
            for _ in range(batch):
                tid = (tid + 1) & 0xFFFF
                unit = UNIT
                if kind == "truncated":
                    pdu, what, n = gen.truncated()
                    rule = "03"
                else:
                    pdu, what, n = gen.request()
                    rule = _rule(pdu)
                if kind == "foreign":
                    unit = rng.choice([2, 3, 17, 200, 247, 255])
                    rule = "0B"
                expects.append(Expect(tid, unit, pdu[0], rule, f"{kind} {what}", n))
                data += _frame(tid, unit, pdu)
            rep.frames += batch
            t0 = time.monotonic()
            if kind == "torn":
                # cut anywhere: inside a header, between frames, inside a PDU
                cuts = sorted(rng.sample(range(1, len(data)), k=min(2, len(data) - 1)))
                await link.send(
                    *(data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True))
                )
            else:
                await link.send(data)
            for e in expects:
                try:
                    tid_r, unit_r, pdu_r = await link.answer()
                except (asyncio.IncompleteReadError, ConnectionError) as exc:
                    rep.mismatches.append(f"{e.what}: connection lost waiting ({exc!r})")
                    await link.close()
                    await link.open()
                    break
                rep.answers += 1
                if (problem := _check(e, tid_r, unit_r, pdu_r)) is not None:
                    rep.mismatches.append(problem)
                rep.outcomes[
                    f"{pdu_r[0] & 0x7F:02X}/" + (f"{pdu_r[1]:02X}" if pdu_r[0] & 0x80 else "ok")
                ] += 1
            rep.slowest_s = max(rep.slowest_s, time.monotonic() - t0)
    finally:
        await link.close()
    return rep


async def fuzz(
    port: int,
    *,
    frames: int = 10_000,
    connections: int = 8,
    seed: int = 0,
    host: str = "127.0.0.1",
    regmap: RegisterMap | None = None,
) -> FuzzReport:
    """Send ``frames`` fuzzed frames over ``connections`` connections at once."""
    regmap = regmap or builtin_map()
    each = -(-frames // connections)
    reports = await asyncio.gather(
        *(_one_connection(port, host, seed * 1000 + i, each, regmap) for i in range(connections))
    )
    total = FuzzReport()
    for r in reports:
        total.merge(r)
    return total


async def after_fuzz(port: int, *, host: str = "127.0.0.1") -> list[str]:
    """What must hold once the fuzzing stops: the PLC scans, and every tag is in its range.

    A fuzzed write may have held the plant (``lab.hold_at_scan``, as an HMI stepping in
    lockstep does): that hold is released first, as such an HMI would."""
    from hmi_client.config import PlcConnection
    from hmi_client.tags import TagClient

    problems: list[str] = []
    async with TagClient(PlcConnection(host=host, port=port, timeout_s=TIMEOUT_S)) as plc:
        await plc.write({"lab.hold_at_scan": 0})
        first = (await plc.read("plant.scan_count"))["plant.scan_count"]
        for _ in range(100):
            await asyncio.sleep(0.05)
            now = (await plc.read("plant.scan_count"))["plant.scan_count"]
            if now > first:
                break
        else:
            problems.append(f"the PLC stopped scanning at scan {first:.0f}")
        values = await plc.read(*(t.name for t in plc.map))
    for name, v in values.items():
        t = plc.map[name]
        if math.isnan(v) or not t.lo <= v <= t.hi:
            problems.append(f"{name} = {v} outside {t.lo}..{t.hi}")
    return problems


async def _plain_reads(port: int, frames: int, connections: int) -> float:
    """Frames per second of plain FC03 reads, the baseline."""

    async def one(n: int) -> None:
        link = _Link(port, "127.0.0.1")
        await link.open()
        for tid in range(n):
            await link.send(_frame(tid, UNIT, struct.pack(">BHH", 3, 0x0040, 64)))
            await link.answer()
        await link.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(one(frames // connections) for _ in range(connections)))
    return frames / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    from bench.common import free_port, pin, process, soft_plc, wait_port

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--connections", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    pin(1)
    port = free_port()
    with process(soft_plc(port, 1)) as plc:
        wait_port(port)
        base = asyncio.run(_plain_reads(port, min(args.frames, 20_000), args.connections))
        t0 = time.perf_counter()
        rep = asyncio.run(
            fuzz(port, frames=args.frames, connections=args.connections, seed=args.seed)
        )
        wall = time.perf_counter() - t0
        after = asyncio.run(after_fuzz(port))
        alive = plc.poll() is None
    rate = rep.frames / wall
    print(
        f"modbus fuzz: {rep.frames} frames on {args.connections} connections in {wall:.1f} s "
        f"({rate:.0f}/s; plain reads {base:.0f}/s, ratio {rate / base:.2f})"
    )
    print(f"  kinds {dict(rep.kinds)}")
    print(f"  answers {rep.answers}, bad headers closed {rep.closed_on_bad_header}, "
          f"slowest wait {1000 * rep.slowest_s:.1f} ms, server alive {alive}")  # fmt: skip
    print(f"  outcomes (fc/exception) {dict(rep.outcomes.most_common(12))}")
    print(
        f"  mismatches {len(rep.mismatches)}" + "".join(f"\n    {m}" for m in rep.mismatches[:10])
    )
    print(f"  afterwards: {'; '.join(after) or 'scanning, every tag in its range'}")
    return 0 if alive and not rep.mismatches and not after else 1


if __name__ == "__main__":
    sys.exit(main())
