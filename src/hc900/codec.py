"""32-bit values on 16-bit registers in the HC900's four word orders.

The HC900 manual ("Modbus Double Register Format") names the byte orders by where the IEEE-754
bytes (4 = most significant) land on the wire. The same order applies to floats and to 32-bit
integers, and to function codes 3, 4 and 16 alike.

| format | wire bytes | common name |
|---|---|---|
| FP_B (default) | 4 3 2 1 | ABCD |
| FP_BB | 3 4 1 2 | BADC |
| FP_L | 1 2 3 4 | DCBA |
| FP_LB | 2 1 4 3 | CDAB |
"""

from __future__ import annotations

import enum
import struct

from hc900.registers import DataType


class FloatFormat(enum.StrEnum):
    """Word and byte order of 32-bit values, by the HC900's own names."""

    FP_B = "FP_B"
    FP_BB = "FP_BB"
    FP_L = "FP_L"
    FP_LB = "FP_LB"


# Index into the big-endian bytes (A B C D) for each wire position.
_WIRE_ORDER: dict[FloatFormat, tuple[int, int, int, int]] = {
    FloatFormat.FP_B: (0, 1, 2, 3),
    FloatFormat.FP_BB: (1, 0, 3, 2),
    FloatFormat.FP_L: (3, 2, 1, 0),
    FloatFormat.FP_LB: (2, 3, 0, 1),
}
# Each order is its own inverse (a permutation of order 2), so the same table decodes.
_STRUCT = {DataType.FLOAT32: struct.Struct(">f"), DataType.UINT32: struct.Struct(">I")}


def _to_words(raw: bytes, fmt: FloatFormat) -> tuple[int, int]:
    a, b, c, d = (raw[i] for i in _WIRE_ORDER[fmt])
    return (a << 8) | b, (c << 8) | d


def _from_words(words: tuple[int, int] | list[int], fmt: FloatFormat) -> bytes:
    wire = bytes((words[0] >> 8, words[0] & 0xFF, words[1] >> 8, words[1] & 0xFF))
    return bytes(wire[i] for i in _WIRE_ORDER[fmt])


def encode_value(value: float, dtype: DataType, fmt: FloatFormat = FloatFormat.FP_B) -> list[int]:
    """Encode one engineering value into its registers (1 for UINT16, 2 for 32-bit types).

    Raises ValueError for an integer type given a value it cannot hold.
    """
    if dtype is DataType.UINT16:
        ivalue = int(value)
        if ivalue != value or not 0 <= ivalue <= 0xFFFF:
            raise ValueError(f"{value!r} is not a 16-bit unsigned integer")
        return [ivalue]
    if dtype is DataType.UINT32:
        ivalue = int(value)
        if ivalue != value or not 0 <= ivalue <= 0xFFFFFFFF:
            raise ValueError(f"{value!r} is not a 32-bit unsigned integer")
        return list(_to_words(_STRUCT[dtype].pack(ivalue), fmt))
    if dtype is DataType.FLOAT32:
        return list(_to_words(_STRUCT[dtype].pack(value), fmt))
    raise ValueError(f"{dtype} is not a register type")


def decode_value(
    words: list[int] | tuple[int, ...], dtype: DataType, fmt: FloatFormat = FloatFormat.FP_B
) -> float:
    """Decode the registers of one value (as many as ``dtype.words``) into a number."""
    if len(words) != dtype.words:
        raise ValueError(f"{dtype} takes {dtype.words} registers, got {len(words)}")
    if dtype is DataType.UINT16:
        return float(words[0])
    value: float = _STRUCT[dtype].unpack(_from_words((words[0], words[1]), fmt))[0]
    return float(value)
