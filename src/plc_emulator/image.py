"""The PLC's register image: tag values, their words on the wire, and write validation.

Protocol-neutral: the Modbus adapter turns requests into ``read``/``write`` calls and a
``RequestRejected`` into an exception response. A write is validated whole (every word mapped
to a writable tag, whole 32-bit values, every value in range and allowed by the PLC's state)
before any of it is applied, so a refused request changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import NamedTuple

from hc900 import FloatFormat, RegisterMap, Table, Tag, decode_value, encode_value
from hc900.errors import ValueOutOfRange
from hc900.registers import DataType
from plc_emulator.errors import ExceptionCode, RequestRejected

# Given a tag and the value a client wants to write, return a reason to refuse it (answered
# with exception 03) or None. The scan engine supplies it: it knows the PLC's state.
WritePolicy = Callable[[Tag, float], str | None]

_SPACE = 0x10000


class Write(NamedTuple):
    """One applied write, queued for the scan engine's side effects."""

    tag: str
    value: float


class RegisterImage:
    """Values by tag name, and the words each table serves."""

    def __init__(self, regmap: RegisterMap, fmt: FloatFormat = FloatFormat.FP_B) -> None:
        self.map = regmap
        self.format = fmt
        self.values: dict[str, float] = {t.name: 0.0 for t in regmap}
        self._words: dict[Table, list[int]] = {t: [0] * _SPACE for t in Table}
        self.pending: list[Write] = []
        self.policy: WritePolicy | None = None
        self.on_write: Callable[[], None] | None = None  # told after every applied client write
        self._tags = {t.name: t for t in regmap}

    # ----- the PLC side: no checks, the scan engine owns these values --------------------
    def set(self, name: str, value: float) -> None:
        """Publish a value (the scan engine's view is always right: no range check)."""
        tag = self._tags[name]
        self.values[name] = value
        words = self._words[tag.table]
        if tag.type is DataType.BIT:
            words[tag.address] = 1 if value else 0
        elif tag.type is DataType.UINT16:
            words[tag.address] = int(value) & 0xFFFF
        else:
            if tag.type is DataType.UINT32:
                value = int(value) & 0xFFFFFFFF
            words[tag.address : tag.end] = encode_value(value, tag.type, self.format)

    def set_many(self, items: Iterable[tuple[str, float]]) -> None:
        for name, value in items:
            self.set(name, value)

    # ----- the client side ---------------------------------------------------------------
    def _area(self, table: Table, address: int, count: int) -> None:
        if self.map.area_of(table, address, count) is None:
            raise RequestRejected(
                ExceptionCode.ILLEGAL_ADDRESS,
                f"{table} 0x{address:04X}+{count} is outside every mapped area",
            )

    def read(self, table: Table, address: int, count: int) -> list[int]:
        """Words (or bits as 0/1) ``address .. address+count-1``; unmapped ones read 0."""
        self._area(table, address, count)
        return self._words[table][address : address + count]

    def write(
        self, table: Table, address: int, words: list[int], *, single: bool = False
    ) -> list[Write]:
        """Validate and apply a write of ``words`` (bits as 0/1) at ``address``.

        ``single`` marks FC06, which the HC900 takes for 16-bit integers only.
        Raises RequestRejected (02 for addresses, 03 for values) and applies nothing then.
        """
        self._area(table, address, len(words))
        staged: list[tuple[Tag, float]] = []
        i = 0
        while i < len(words):
            hit = self.map.at(table, address + i)
            if hit is None:
                raise RequestRejected(
                    ExceptionCode.ILLEGAL_ADDRESS,
                    f"nothing is mapped at {table} 0x{address + i:04X}",
                )
            tag, offset = hit
            if not tag.writable:
                raise RequestRejected(
                    ExceptionCode.ILLEGAL_ADDRESS, f"{tag.name} is read only", tag=tag.name
                )
            if single and tag.type is not DataType.UINT16 and tag.type is not DataType.BIT:
                raise RequestRejected(
                    ExceptionCode.ILLEGAL_ADDRESS,
                    f"{tag.name} is a {tag.type}: write it with function code 16",
                    tag=tag.name,
                )
            if offset != 0 or i + tag.words > len(words):
                raise RequestRejected(
                    ExceptionCode.ILLEGAL_ADDRESS,
                    f"{tag.name} is a {tag.type}: a write must cover all {tag.words} registers",
                    tag=tag.name,
                )
            value = (
                decode_value(words[i : i + tag.words], tag.type, self.format)
                if tag.type is not DataType.BIT
                else float(words[i])
            )
            try:
                tag.check(value)
            except ValueOutOfRange as exc:
                raise RequestRejected(ExceptionCode.ILLEGAL_VALUE, str(exc), tag=tag.name) from exc
            if self.policy is not None and (reason := self.policy(tag, value)) is not None:
                raise RequestRejected(
                    ExceptionCode.ILLEGAL_VALUE, f"{tag.name}: {reason}", tag=tag.name
                )
            staged.append((tag, value))
            i += tag.words
        applied = []
        for tag, value in staged:
            self.set(tag.name, value)
            applied.append(Write(tag.name, value))
        self.pending.extend(applied)
        if self.on_write is not None:
            self.on_write()
        return applied

    def drain(self) -> list[Write]:
        """The writes applied since the last call, oldest first."""
        out, self.pending = self.pending, []
        return out
