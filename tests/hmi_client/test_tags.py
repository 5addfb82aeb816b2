"""The tag client against a real soft-PLC, through both front doors."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from hc900 import FloatFormat, Tuning, builtin_map
from hmi_client.config import PlcConnection
from hmi_client.errors import PlcUnavailable, RequestRefused, TagError
from hmi_client.modbus_client import ModbusTransport
from hmi_client.recorder import SAMPLE_TAGS
from hmi_client.tags import TagClient, plan_reads
from tests.conftest import free_port
from tests.hmi_client.conftest import CountingTransport, ImageTransport


def client_for(plc: Any, door: str, **conn: Any) -> tuple[TagClient, CountingTransport]:
    c = PlcConnection(port=plc.port, float_format=plc.cfg.float_format, **conn)
    inner: Any = (
        ImageTransport(plc.engine.image, plc.call)
        if door == "in-process"
        else ModbusTransport("127.0.0.1", plc.port, unit=c.unit, timeout_s=2)
    )
    t = CountingTransport(inner)
    return TagClient(c, transport=t), t


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout=30))


@pytest.mark.parametrize("fmt", [f.value for f in FloatFormat])
def test_read_and_write_by_name(start_plc: Any, front_door: str, fmt: str) -> None:
    plc = start_plc(float_format=fmt)
    client, _ = client_for(plc, front_door)

    async def go() -> dict[str, float]:
        async with client:
            await client.write(
                {"loop1.wsp": 62.5, "plant.outflow_valve_pct": 80.0, "lab.episode": 7}
            )
            return await client.read(
                "loop1.wsp",
                "loop1.pv",
                "plant.outflow_valve_pct",
                "lab.episode",
                "loop1.auto",
                "plant.pump_run",
            )

    v = run(go())
    assert v["loop1.wsp"] == 62.5
    assert v["loop1.pv"] == pytest.approx(60.0, abs=0.1)
    assert v["plant.outflow_valve_pct"] == 80.0
    assert v["lab.episode"] == 7
    assert (v["loop1.auto"], v["plant.pump_run"]) == (1.0, 1.0)
    assert plc.value("loop1.wsp") == 62.5


def test_gains_in_per_second_units(start_plc: Any, front_door: str) -> None:
    plc = start_plc()
    client, _ = client_for(plc, front_door)

    async def go() -> dict[str, float]:
        async with client:
            await client.write_tuning(Tuning(kp=2.997, ki=2.997 / 116.8, kd=0.0))
            return await client.read("loop1.gain", "loop1.reset", "loop1.rate")

    v = run(go())
    assert v == pytest.approx(
        {"loop1.gain": 2.997, "loop1.reset": 60 / 116.8, "loop1.rate": 0.0}, rel=1e-6
    )


def test_real_hc900_rounds_tiny_rates_to_zero(start_plc: Any) -> None:
    plc = start_plc()
    client, _ = client_for(plc, "modbus", real_hc900=True)

    async def go() -> float:
        async with client:
            await client.write_tuning(Tuning(kp=4.0, ki=4 / 60, kd=0.04))  # rate 0.01 s
            return (await client.read("loop1.rate"))["loop1.rate"]

    assert run(go()) == 0.0


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"loop1.gian": 4.0}, "did you mean loop1.gain"),
        ({"loop1.gain": 5000.0}, "outside 0.1..1000"),
        ({"loop1.gain": float("nan")}, "outside"),
        ({"loop1.pv": 50.0}, "read only"),
        (
            {"loop1.wsp": 61.0, "loop1.reset": 99.0},
            "loop1.reset",
        ),  # first fine, second bad: none sent
    ],
)
def test_bad_writes_never_reach_the_plc(
    start_plc: Any, front_door: str, values: dict[str, float], message: str
) -> None:
    plc = start_plc()
    client, t = client_for(plc, front_door)

    async def go() -> None:
        async with client:
            await client.write(values)

    with pytest.raises(TagError, match=message):
        run(go())
    assert t.writes == 0
    assert plc.value("loop1.wsp") == 60.0


def test_plc_refusal_names_the_tag_and_code(start_plc: Any, front_door: str) -> None:
    plc = start_plc()
    client, _ = client_for(plc, front_door)

    async def go() -> None:
        async with client:
            await client.write({"loop1.out": 50.0})  # in range, but the loop is in auto

    with pytest.raises(RequestRefused, match=r"loop1\.out") as exc:
        run(go())
    assert exc.value.code == 3
    assert exc.value.tags == ("loop1.out",)


def test_reads_are_batched(start_plc: Any, front_door: str) -> None:
    plc = start_plc()
    client, t = client_for(plc, front_door)

    async def go() -> None:
        async with client:
            await client.read(*SAMPLE_TAGS)  # one contiguous block: one request
            assert t.reads == 1
            await client.read(
                "loop1.pv",
                "loop1.wsp",
                "loop1.out",
                "loop1.gain",
                "loop1.reset",
                "loop1.rate",
                "loop1.auto",
                "loop1.status",
            )
            assert t.reads == 3  # 0x40-0x53 and 0xFA-0xFF: the gap between is too wide
            every = [tag.name for tag in builtin_map()]
            await client.read(*every)

    run(go())
    spans = plan_reads(builtin_map(), list(builtin_map()), max_registers=127)
    assert all(s.length <= 127 for s in spans)
    assert t.reads == 3 + len(spans)
    assert len(spans) <= 12


def test_plan_never_crosses_an_area() -> None:
    m = builtin_map()
    spans = plan_reads(m, [m["ai.pump_pct"], m["plant.time_s"]], max_registers=127, max_gap=127)
    assert len(spans) == 2  # AI area ends at 0x18BF, Variables start at 0x18C0


def test_custom_map_on_both_sides(start_plc: Any, tmp_path: Path) -> None:
    site = tmp_path / "site.json"
    moved = 0x18C0 + 2 * 199  # Variable 200
    site.write_text(
        json.dumps(
            {
                "tag": [
                    {
                        "name": "lab.episode",
                        "address": moved,
                        "access": "RW",
                        "type": "uint32",
                        "range": [0, 1e6],
                    }
                ]
            }
        ),
        encoding="utf-8",
    )
    plc = start_plc(map_file=site)
    c = PlcConnection(port=plc.port, map_file=site)

    async def go() -> tuple[float, float]:
        async with TagClient(c) as client:
            await client.write({"lab.episode": 42})
            got = (await client.read("lab.episode"))["lab.episode"]
        async with TagClient(PlcConnection(port=plc.port)) as default:  # built-in map: old address
            old = (await default.read("lab.episode"))["lab.episode"]
        return got, old

    got, old = run(go())
    assert got == 42
    assert old == 0  # nothing there any more: unmapped words inside the area read zero


def test_unit_and_format_mismatch_are_visible(start_plc: Any) -> None:
    plc = start_plc(unit=5, float_format="FP_LB")

    async def go() -> float:
        async with TagClient(PlcConnection(port=plc.port, unit=5, float_format="FP_B")) as c:
            return (await c.read("loop1.pv"))["loop1.pv"]

    assert run(go()) != pytest.approx(60.0, abs=1)  # wrong word order: garbage, not 60

    async def wrong_unit() -> None:
        async with TagClient(PlcConnection(port=plc.port, unit=1, retries=0)) as c:
            await c.read("loop1.pv")

    with pytest.raises(RequestRefused) as exc:
        run(wrong_unit())
    assert exc.value.code == 11


def test_reconnects_after_the_plc_comes_back(plc_process: Any) -> None:
    port = free_port()
    first = plc_process("--port", str(port))
    conn = PlcConnection(port=port, retries=8, backoff_s=0.1, backoff_max_s=0.5, timeout_s=1)

    async def go() -> float:
        async with TagClient(conn) as c:
            await c.read("loop1.pv")
            first.stop()
            loop = asyncio.get_running_loop()
            loop.call_later(0.5, lambda: plc_process("--port", str(port)))
            return (await c.read("loop1.pv"))["loop1.pv"]

    assert run(go()) == pytest.approx(60.0, abs=0.1)


def test_no_plc_is_a_clear_error() -> None:
    port = free_port()

    async def go() -> None:
        async with TagClient(
            PlcConnection(port=port, retries=1, backoff_s=0.01, timeout_s=0.5)
        ) as c:
            await c.read("loop1.pv")

    with pytest.raises(PlcUnavailable, match=f"127.0.0.1:{port}"):
        run(go())


def test_plc_errors_survive_pickling_as_raised() -> None:
    """A benchmark's worker process or a Ray task sends the error back pickled."""
    import pickle

    from hmi_client.errors import PlcTimeout, RequestRefused

    err = RequestRefused(3, "writing loop1.wsp = 60", tags=("loop1.wsp",))
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is RequestRefused and str(back) == str(err)
    assert (back.code, back.tags) == (3, ("loop1.wsp",))
    t = pickle.loads(pickle.dumps(PlcTimeout("no answer", tags=("a",))))
    assert isinstance(t, TimeoutError) and t.tags == ("a",)
