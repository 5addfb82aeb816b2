"""Read and write the PLC's tags by name: units, range checks, batching, reconnects.

    async with TagClient(PlcConnection(host="10.0.0.5", port=502, unit=1)) as plc:
        values = await plc.read("loop1.pv", "loop1.wsp", "plant.time_s")
        await plc.write({"loop1.wsp": 63.0})
        await plc.write_tuning(Tuning(kp=4.0, ki=4 / 60, kd=0.04))

A write is checked against the map (tag exists, is writable, value in range and finite) before
anything is sent; a refused value raises TagError naming the tag and nothing reaches the PLC.
Reads are batched: tags of one table and one mapped area that lie close together are read in as
few requests as the register limit allows.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterable, Mapping
from types import TracebackType
from typing import NamedTuple, TypeVar

import structlog

from hc900 import (
    FloatFormat,
    HC900Tuning,
    RegisterMap,
    Table,
    Tag,
    Tuning,
    builtin_map,
    decode_value,
    encode_value,
)
from hc900.errors import TagNotFound, ValueOutOfRange
from hc900.loop_tags import LoopTags
from hc900.registers import DataType
from hc900.tuning import HC900_MIN_RATE_MIN
from hmi_client.config import PlcConnection
from hmi_client.errors import PlcError, PlcTimeout, PlcUnavailable, RequestRefused, TagError
from hmi_client.modbus_client import ModbusTransport, Transport
from labcore.tls import client_context

log = structlog.get_logger("hmi_client")

MAX_BITS = 2000
T = TypeVar("T")


class ReadSpan(NamedTuple):
    """One read request and the tags it brings back."""

    table: Table
    start: int
    length: int  # registers (or bits)
    tags: tuple[Tag, ...]


def register_map(conn: PlcConnection) -> RegisterMap:
    """The register map a connection is read through: the built-in HC900 map, or its site map
    file laid over it."""
    return builtin_map().with_file(conn.map_file) if conn.map_file else builtin_map()


def plan_reads(
    regmap: RegisterMap, tags: Iterable[Tag], *, max_registers: int = 127, max_gap: int = 32
) -> list[ReadSpan]:
    """Group tags into as few requests as the limits allow (never across an area boundary)."""
    spans: list[ReadSpan] = []
    by_table: dict[Table, list[Tag]] = {}
    for tag in tags:
        by_table.setdefault(tag.table, []).append(tag)
    for table, group in by_table.items():
        limit = MAX_BITS if table in (Table.COIL, Table.DISCRETE) else max_registers
        group = sorted(set(group), key=lambda t: t.address)
        current: list[Tag] = []
        for tag in group:
            if current:
                start = current[0].address
                gap = tag.address - max(t.end for t in current)
                fits = tag.end - start <= limit and gap <= max_gap
                same_area = regmap.area_of(table, start, tag.end - start) is not None
                if not (fits and same_area):
                    spans.append(_span(table, current))
                    current = []
            current.append(tag)
        if current:
            spans.append(_span(table, current))
    return spans


def _span(table: Table, tags: list[Tag]) -> ReadSpan:
    start = tags[0].address
    return ReadSpan(table, start, max(t.end for t in tags) - start, tuple(tags))


class TagClient:
    """Async tag access to one PLC, with reconnects (exponential backoff) on lost connections."""

    def __init__(
        self,
        conn: PlcConnection,
        *,
        regmap: RegisterMap | None = None,
        transport: Transport | None = None,
    ) -> None:
        self.conn = conn
        self.map = regmap or register_map(conn)
        self.format: FloatFormat = conn.float_format
        tls = conn.tls
        self.transport: Transport = transport or ModbusTransport(
            conn.host,
            conn.port,
            unit=conn.unit,
            timeout_s=conn.timeout_s,
            sslctx=client_context(*tls) if tls else None,
        )
        self._connected = False
        self._plans: dict[tuple[str, ...], list[ReadSpan]] = {}

    async def __aenter__(self) -> TagClient:
        await self.connect()
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def connect(self) -> None:
        await self._with_retries("connect", self._connect_once)

    async def _connect_once(self) -> None:
        await self.transport.connect()
        self._connected = True

    async def close(self) -> None:
        self._connected = False
        await self.transport.close()

    async def _with_retries(self, what: str, op: Callable[[], Awaitable[T]]) -> T:
        delay = self.conn.backoff_s
        for attempt in range(self.conn.retries + 1):
            try:
                if not self._connected and op is not self._connect_once:
                    await self._connect_once()
                return await op()
            except (PlcUnavailable, PlcTimeout) as exc:
                self._connected = False
                if attempt == self.conn.retries:
                    raise
                log.warning(
                    "plc_retry", what=what, attempt=attempt + 1, delay_s=delay, error=str(exc)
                )
                await asyncio.sleep(delay)
                delay = min(max(delay * 2, 0.01), self.conn.backoff_max_s)
        raise AssertionError("unreachable")

    # ----- names -----------------------------------------------------------------------
    def tag(self, name: str) -> Tag:
        try:
            return self.map[name]
        except TagNotFound as exc:
            raise TagError(str(exc)) from exc

    # ----- reading ---------------------------------------------------------------------
    async def read(self, *names: str) -> dict[str, float]:
        """Current values of ``names`` in engineering units."""
        key = tuple(names)
        plan = self._plans.get(key)
        if plan is None:
            tags = [self.tag(n) for n in names]
            plan = plan_reads(
                self.map, tags, max_registers=self.conn.max_registers, max_gap=self.conn.max_gap
            )
            self._plans[key] = plan
        out: dict[str, float] = {}
        for span in plan:
            words = await self._read_span(span)
            for tag in span.tags:
                off = tag.address - span.start
                if tag.type is DataType.BIT:
                    out[tag.name] = float(words[off])
                else:
                    out[tag.name] = decode_value(
                        words[off : off + tag.words], tag.type, self.format
                    )
        return {n: out[n] for n in names}

    async def _read_span(self, span: ReadSpan) -> list[int]:
        async def once() -> list[int]:
            try:
                return await self.transport.read(span.table, span.start, span.length)
            except RequestRefused as exc:
                raise RequestRefused(
                    exc.code,
                    f"reading {', '.join(t.name for t in span.tags)}",
                    tags=tuple(t.name for t in span.tags),
                ) from exc

        return await self._with_retries("read", once)

    # ----- writing ---------------------------------------------------------------------
    def check_write(self, values: Mapping[str, float]) -> list[tuple[Tag, float]]:
        """Validate a write without sending anything; raise TagError naming the tag."""
        if self.conn.read_only:
            raise TagError(f"read-only mode: refusing to write {', '.join(values)}")
        checked = []
        for name, value in values.items():
            tag = self.tag(name)
            if not tag.writable:
                raise TagError(f"{name} is read only")
            try:
                checked.append((tag, tag.check(float(value))))
            except (ValueOutOfRange, TypeError, ValueError) as exc:
                raise TagError(str(exc)) from exc
        return checked

    async def write(self, values: Mapping[str, float]) -> None:
        """Write tags in the order given, each checked first (see module docstring)."""
        for tag, value in self.check_write(values):
            await self._write_one(tag, value)
            log.debug("tag_written", tag=tag.name, value=value)

    async def _write_one(self, tag: Tag, value: float) -> None:
        async def once() -> None:
            try:
                if tag.type is DataType.BIT:
                    await self.transport.write_coil(tag.address, bool(value))
                elif tag.type is DataType.UINT16:
                    await self.transport.write_register(tag.address, int(value))
                else:
                    await self.transport.write_registers(
                        tag.address, encode_value(value, tag.type, self.format)
                    )
            except RequestRefused as exc:
                raise RequestRefused(
                    exc.code, f"writing {tag.name} = {value:g}", tags=(tag.name,)
                ) from exc

        await self._with_retries("write", once)

    def tuning_for(self, gains: Tuning) -> HC900Tuning:
        """Gains in HC900 units; on a real HC900 a Rate below 0.1 min becomes 0 (warned)."""
        hc = gains.to_hc900()
        if self.conn.real_hc900 and 0 < hc.rate < HC900_MIN_RATE_MIN:
            log.warning(
                "rate_rounded_to_zero",
                rate_min=hc.rate,
                reason="an HC900 accepts Rate 0 or 0.1-10 min",
            )
            hc = HC900Tuning(gain=hc.gain, reset=hc.reset, rate=0.0)
        return hc

    async def read_tuning(self, *, loop: int = 1) -> Tuning:
        """The loop's tuning: Gain, Reset and Rate as kp, ki [1/s], kd [s], with its ktau and Tf
        where the map has them (the soft-PLC's lab block; else the law's defaults)."""
        tags = LoopTags(loop)
        law = [t for t in tags.law if t in self.map]
        v = await self.read(*tags.tuning, *law)
        return Tuning.from_hc900(tags.read_tuning(v), **{t.split(".")[1]: v[t] for t in law})

    def tuning_values(self, t: Tuning, *, loop: int = 1) -> tuple[dict[str, float], HC900Tuning]:
        """The writes of a whole tuning to loop ``loop`` (Gain, Reset, Rate; ktau and Tf where
        the map has them), and its Gain/Reset/Rate as the controller will hold them."""
        tags = LoopTags(loop)
        hc = self.tuning_for(t)
        values = tags.tuning_values(hc)
        values.update({tag: float(getattr(t, tag.split(".")[1])) for tag in tags.law
                       if tag in self.map})  # fmt: skip
        return values, hc

    async def write_tuning(self, t: Tuning, *, loop: int = 1) -> HC900Tuning:
        """Write a whole tuning to the loop (:meth:`tuning_values`), checked before anything is
        sent."""
        values, hc = self.tuning_values(t, loop=loop)
        await self.write(values)
        return hc


__all__ = ["PlcError", "ReadSpan", "TagClient", "TagError", "plan_reads", "register_map"]
