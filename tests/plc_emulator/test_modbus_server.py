"""The soft-PLC over real loopback sockets: answers, exceptions, float formats, many clients."""

from __future__ import annotations

import asyncio
import struct
import time
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient, ModbusTcpClient

from hc900 import FloatFormat
from tests.plc_emulator.modbus_raw import RawModbus, words

# The manual's byte order per format: which IEEE byte (4 = most significant) goes where on the
# wire. Decoding through this table checks the emulator independently of hc900.codec.
WIRE_BYTES = {
    "FP_B": (4, 3, 2, 1),
    "FP_BB": (3, 4, 1, 2),
    "FP_L": (1, 2, 3, 4),
    "FP_LB": (2, 1, 4, 3),
}


def f32_from_wire(regs: list[int], fmt: str) -> float:
    wire = struct.pack(">HH", *regs)
    ieee = bytearray(4)
    for pos, byte_no in enumerate(WIRE_BYTES[fmt]):
        ieee[4 - byte_no] = wire[pos]
    return float(struct.unpack(">f", bytes(ieee))[0])


def f32_to_wire(value: float, fmt: str) -> list[int]:
    ieee = struct.pack(">f", value)
    wire = bytes(ieee[4 - b] for b in WIRE_BYTES[fmt])
    return list(struct.unpack(">HH", wire))


@pytest.mark.parametrize("fmt", [f.value for f in FloatFormat])
def test_floats_in_every_word_order(start_plc: Any, fmt: str) -> None:
    plc = start_plc(float_format=fmt, speed=1.0)
    with ModbusTcpClient("127.0.0.1", port=plc.port, timeout=5) as c:
        regs = c.read_holding_registers(0x0040, count=14, device_id=1).registers
        assert f32_from_wire(regs[0:2], fmt) == pytest.approx(60.0, abs=0.01)  # loop1.pv
        assert f32_from_wire(regs[12:14], fmt) == pytest.approx(4.0)  # loop1.gain
        assert not c.write_registers(0x0044, f32_to_wire(62.5, fmt), device_id=1).isError()
        assert (
            f32_from_wire(c.read_holding_registers(0x0044, count=2, device_id=1).registers, fmt)
            == 62.5
        )
        ai = c.read_input_registers(0x07D0, count=2, device_id=1).registers
        assert f32_from_wire(ai, fmt) == pytest.approx(60.0, abs=0.01)
        # 32-bit integers use the same order: the scan counter grows
        n1 = c.read_holding_registers(0x18C2, count=2, device_id=1).registers
        time.sleep(0.3)
        n2 = c.read_holding_registers(0x18C2, count=2, device_id=1).registers
        to_int = {
            "FP_B": lambda r: (r[0] << 16) | r[1],
            "FP_LB": lambda r: (r[1] << 16) | r[0],
            "FP_BB": lambda r: (_swap(r[0]) << 16) | _swap(r[1]),
            "FP_L": lambda r: (_swap(r[1]) << 16) | _swap(r[0]),
        }[fmt]
        assert to_int(n2) > to_int(n1) >= 0
        assert to_int(n2) < 1000


def _swap(word: int) -> int:
    return ((word & 0xFF) << 8) | (word >> 8)


EXCEPTIONS = [
    # (request PDU, expected response PDU, what)
    (struct.pack(">BHH", 3, 0x0040, 0), bytes([0x83, 0x03]), "FC03 count 0"),
    (struct.pack(">BHH", 3, 0x0040, 128), bytes([0x83, 0x03]), "FC03 over 127"),
    (struct.pack(">BHH", 4, 0x07D0, 128), bytes([0x84, 0x03]), "FC04 over 127"),
    (struct.pack(">BHH", 3, 0x0200, 2), bytes([0x83, 0x02]), "outside every area"),
    (struct.pack(">BHH", 3, 0x00F0, 0x20), bytes([0x83, 0x02]), "runs off the loop area"),
    (
        struct.pack(">BHHB", 16, 0x0040, 2, 4) + struct.pack(">f", 1.0),
        bytes([0x90, 0x02]),
        "read-only PV",
    ),
    (
        struct.pack(">BHHB", 16, 0x004C, 2, 4) + bytes.fromhex("7FC00000"),
        bytes([0x90, 0x03]),
        "NaN gain",
    ),
    (
        struct.pack(">BHHB", 16, 0x004C, 2, 4) + struct.pack(">f", 5000.0),
        bytes([0x90, 0x03]),
        "gain too big",
    ),
    (struct.pack(">BHHB", 16, 0x004C, 0, 0), bytes([0x90, 0x03]), "FC16 count 0"),
    (
        struct.pack(">BHHB", 16, 0x004C, 2, 3) + b"\x00\x00\x00",
        bytes([0x90, 0x03]),
        "FC16 byte count",
    ),
    (struct.pack(">BHHB", 16, 0x004E, 1, 2) + b"\x00\x00", bytes([0x90, 0x02]), "half a float"),
    (struct.pack(">BHH", 6, 0x004C, 1), bytes([0x86, 0x02]), "FC06 on a float"),
    (struct.pack(">BHH", 6, 0x00FA, 7), bytes([0x86, 0x03]), "auto/manual 7"),
    (struct.pack(">BHH", 5, 0x0000, 0x1234), bytes([0x85, 0x03]), "FC05 value"),
    (struct.pack(">BHH", 1, 0x0000, 0), bytes([0x81, 0x03]), "FC01 count 0"),
    (struct.pack(">BHH", 2, 0x0020, 1), bytes([0x82, 0x02]), "FC02 outside"),
    (struct.pack(">BHHB", 15, 0, 1, 1) + b"\x01", bytes([0x8F, 0x01]), "FC15 not on an HC900"),
    (bytes([0x2B, 0x0E, 0x01, 0x00]), bytes([0xAB, 0x01]), "FC43 not on an HC900"),
    (
        struct.pack(">BHH", 0x17, 0, 1) + struct.pack(">HHB", 0, 1, 2) + b"\x00\x00",
        bytes([0x97, 0x01]),
        "FC23",
    ),
    (bytes([0x07]), bytes([0x87, 0x01]), "FC07"),
    (bytes([0x41, 0x00]), bytes([0xC1, 0x01]), "user code 0x41"),
    (struct.pack(">BHH", 8, 0x0001, 0), bytes([0x88, 0x01]), "FC08 restart sub-function"),
    # truncated PDUs: 03 with the request's own function code (pymodbus alone: 0x80/01)
    *((bytes([fc]) + b"\x00" * n, bytes([0x80 | fc, 0x03]), f"FC{fc:02d} with {n} data bytes")
      for fc in (1, 2, 3, 4, 5, 6) for n in (0, 3)),
    (struct.pack(">BHH", 16, 0x004C, 2), bytes([0x90, 0x03]), "FC16 without its byte count"),
    (bytes([16]), bytes([0x90, 0x03]), "FC16 alone"),
    (bytes([8, 0]), bytes([0x88, 0x03]), "FC08 half a sub-function"),
    (struct.pack(">BHHH", 3, 0x0040, 2, 0), bytes([0x83, 0x03]), "FC03 with 2 bytes too many"),
    (bytes([0x00, 0x01]), bytes([0x80, 0x01]), "function code 0"),
    (bytes([0x83, 0x00, 0x40, 0x00, 0x02]), bytes([0x83, 0x01]), "an exception code as a request"),
]  # fmt: skip


@pytest.mark.parametrize(("pdu", "expected", "what"), EXCEPTIONS, ids=[e[2] for e in EXCEPTIONS])
def test_bad_requests_get_the_hc900_exception_and_nothing_changes(
    start_plc: Any, pdu: bytes, expected: bytes, what: str
) -> None:
    plc = start_plc(speed=1.0)
    with RawModbus(plc.port) as m:
        before = words(m.read(3, 0x0040, 0x40))
        assert m.request(pdu) == expected, what
        after = words(m.read(3, 0x0040, 0x40))  # the server keeps serving, on the same connection
    # nothing written: only the live PV/output words may move, the settings stay
    assert after[0x0C:0x14] == before[0x0C:0x14]
    assert plc.value("loop1.gain") == pytest.approx(4.0)


def test_limits_and_zeros_inside_an_area(start_plc: Any) -> None:
    plc = start_plc()
    with RawModbus(plc.port) as m:
        r = m.read(3, 0x1800, 127)  # the HC900 maximum: 127 registers in one read
        assert r[0] == 3 and r[1] == 254
        assert words(m.read(3, 0x0048, 4)) == [0, 0, 0, 0]  # unmapped inside loop 1
        assert len(words(m.read(3, 0x004D, 1))) == 1  # half a float reads fine
        assert m.read(1, 0x0000, 2)[:3] == bytes([1, 1, 0b01])  # pump_run on, fallback off
        assert m.read(2, 0x0000, 3) == bytes([2, 1, 0])


def test_unit_ids(start_plc: Any) -> None:
    plc = start_plc(unit=7)
    with RawModbus(plc.port) as m:
        assert m.read(3, 0x0040, 2, unit=7)[0] == 3
        assert m.read(3, 0x0040, 2, unit=0)[0] == 3  # the manual's TCP examples use unit 0
        assert m.read(3, 0x0040, 2, unit=1) == bytes([0x83, 0x0B])


def test_single_writes_coils_and_loopback(start_plc: Any) -> None:
    plc = start_plc()
    with RawModbus(plc.port) as m:
        assert m.request(struct.pack(">BHH", 6, 0x00FA, 0)) == struct.pack(">BHH", 6, 0x00FA, 0)
        assert plc.value("loop1.auto") == 0.0
        assert m.request(struct.pack(">BHH", 5, 0x0000, 0x0000)) == struct.pack(">BHH", 5, 0, 0)
        assert plc.value("plant.pump_run") == 0.0
        assert m.request(struct.pack(">BHH", 5, 0x0000, 0xFF00)) == struct.pack(
            ">BHH", 5, 0, 0xFF00
        )
        assert m.request(struct.pack(">BHH", 8, 0x0000, 0xA55A)) == struct.pack(
            ">BHH", 8, 0, 0xA55A
        )


def test_report_id_like_an_hc900(start_plc: Any) -> None:
    plc = start_plc()
    with RawModbus(plc.port) as m:
        r = m.request(bytes([0x11]))
    assert r[0] == 0x11
    n = r[1]
    body = r[2:]
    assert len(body) == n
    assert body[0] == 0x95 and body[1] == 0xFF  # HC900 C50, running
    assert body[2:18].rstrip(b"\x00").decode("ascii").startswith("HC900")
    assert body[18:20] == b"\x00\x00"  # model id, device class
    count = body[20]
    records = [struct.unpack(">BHH", body[21 + 5 * i : 26 + 5 * i]) for i in range(count)]
    assert (0x04, 0x0040, 2) in records  # two control loops at the fixed map


def test_garbage_does_not_kill_the_server(start_plc: Any) -> None:
    plc = start_plc()
    with RawModbus(plc.port) as m:
        m.sock.sendall(struct.pack(">HHHB", 99, 0, 2, 1) + b"\x03")  # FC03 without its fields
        assert m._recv(9) == struct.pack(">HHHB", 99, 0, 3, 1) + bytes([0x83, 0x03])
    with RawModbus(plc.port) as m:
        assert m.read(3, 0x0040, 2)[0] == 3


def test_pipelined_frames_are_answered_in_order(start_plc: Any) -> None:
    """Several requests in one segment, and one torn across two: every one answered."""
    plc = start_plc()
    frames = [struct.pack(">HHHB", tid, 0, 6, 1) + struct.pack(">BHH", 3, 0x0040, tid)
              for tid in range(1, 6)]  # fmt: skip
    with RawModbus(plc.port) as m:
        blob = b"".join(frames)
        m.sock.sendall(blob[:30])
        time.sleep(0.05)
        m.sock.sendall(blob[30:])
        for tid in range(1, 6):
            head = m._recv(7)
            assert struct.unpack(">HHHB", head)[0] == tid
            body = m._recv(struct.unpack(">HHHB", head)[2] - 1)
            assert body[:2] == bytes([3, 2 * tid])


@pytest.mark.parametrize(
    "header", [struct.pack(">HHHB", 1, 7, 6, 1), struct.pack(">HHHB", 1, 0, 1, 1),
               struct.pack(">HHHB", 1, 0, 300, 1)], ids=["protocol 7", "length 1", "length 300"],
)  # fmt: skip
def test_a_bad_mbap_header_closes_that_connection_only(start_plc: Any, header: bytes) -> None:
    plc = start_plc()
    with RawModbus(plc.port) as other, RawModbus(plc.port) as m:
        m.sock.sendall(header + struct.pack(">BHH", 3, 0x0040, 2))
        assert m.sock.recv(100) == b""  # closed, without an answer
        assert other.read(3, 0x0040, 2)[0] == 3  # the other client goes on


def test_many_clients_at_once(start_plc: Any) -> None:
    plc = start_plc(speed=10.0)

    async def client(i: int) -> int:
        c = AsyncModbusTcpClient("127.0.0.1", port=plc.port, timeout=5)
        await c.connect()
        ok = 0
        try:
            for _ in range(50):
                r = await c.read_holding_registers(0x0040 + (i % 2) * 0x100, count=40, device_id=1)
                ok += not r.isError() and len(r.registers) == 40
        finally:
            c.close()
        return ok

    async def main() -> list[int]:
        return await asyncio.wait_for(asyncio.gather(*(client(i) for i in range(16))), timeout=60)

    assert asyncio.run(main()) == [50] * 16


def test_level_follows_a_setpoint_written_over_modbus(plc_process: Any) -> None:
    plc = plc_process("--speed", "max", "--seed", "1")
    with ModbusTcpClient("127.0.0.1", port=plc.port, timeout=5) as c:
        assert not c.write_registers(0x0044, f32_to_wire(65.0, "FP_B"), device_id=1).isError()
        t0 = f32_from_wire(c.read_holding_registers(0x18C0, count=2, device_id=1).registers, "FP_B")
        deadline = time.monotonic() + 60
        t = t0
        while time.monotonic() < deadline and t < t0 + 900:
            time.sleep(0.05)
            t = f32_from_wire(
                c.read_holding_registers(0x18C0, count=2, device_id=1).registers, "FP_B"
            )
        assert t >= t0 + 900, "the plant did not advance 900 s at max speed within 60 s"
        pv = f32_from_wire(c.read_holding_registers(0x0040, count=2, device_id=1).registers, "FP_B")
    assert pv == pytest.approx(65.0, abs=0.05)


@pytest.mark.parametrize("speed", ["max", "20"])
def test_hold_at_scan_steps_the_plant_in_lockstep(plc_process: Any, speed: str) -> None:
    plc = plc_process("--speed", speed)
    with ModbusTcpClient("127.0.0.1", port=plc.port, timeout=5) as c:

        def scan_count() -> int:
            r = c.read_holding_registers(0x18C2, count=2, device_id=1).registers
            return (r[0] << 16) | r[1]

        def hold(n: int) -> None:
            assert not c.write_registers(
                0x18C0 + 2 * 27, [n >> 16, n & 0xFFFF], device_id=1
            ).isError()

        hold(1)  # hold right away (at max speed the plant would run past any target we guessed)
        time.sleep(0.2)
        start = scan_count()
        time.sleep(0.2)
        assert scan_count() == start
        target = start + 200
        hold(target)
        deadline = time.monotonic() + 30
        while scan_count() < target and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        assert scan_count() == target  # held exactly there
        sample = c.read_holding_registers(0x18C0 + 2 * 29, count=2, device_id=1).registers
        assert ((sample[0] << 16) | sample[1]) == (target - 1) // 10 * 10
        hold(target + 7)
        deadline = time.monotonic() + 10
        while scan_count() < target + 7 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        assert scan_count() == target + 7
        hold(0)  # free running again
        time.sleep(0.3)
        assert scan_count() > target + 7
