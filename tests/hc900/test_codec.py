from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hc900 import DataType, FloatFormat, decode_value, encode_value


def wire(hex_bytes: str) -> list[int]:
    raw = bytes.fromhex(hex_bytes.replace(" ", ""))
    return [(raw[0] << 8) | raw[1], (raw[2] << 8) | raw[3]]


# Every example of the HC900 manual's "Modbus Double Register Format" table (p.10-12).
TABLE = [
    (FloatFormat.FP_B, 100.0, "42 C8 00 00"),
    (FloatFormat.FP_B, 55.32, "42 5D 47 AE"),
    (FloatFormat.FP_BB, 100.0, "C8 42 00 00"),
    (FloatFormat.FP_BB, 55.32, "5D 42 AE 47"),
    (FloatFormat.FP_L, 100.0, "00 00 C8 42"),
    (FloatFormat.FP_L, 55.32, "AE 47 5D 42"),
    (FloatFormat.FP_LB, 100.0, "00 00 42 C8"),
    (FloatFormat.FP_LB, 55.32, "47 AE 42 5D"),
    (FloatFormat.FP_B, 2.0, "40000000"),
    (FloatFormat.FP_B, 1.0, "3F800000"),
    (FloatFormat.FP_B, -1.0, "BF800000"),
    (FloatFormat.FP_B, -100.0, "C2C80000"),
    (FloatFormat.FP_B, 0.5, "3F000000"),
    (FloatFormat.FP_B, -1.75, "BFE00000"),
    (FloatFormat.FP_B, 0.0625, "3D800000"),
]


@pytest.mark.parametrize(("fmt", "value", "on_wire"), TABLE)
def test_manual_examples_encode(fmt: FloatFormat, value: float, on_wire: str) -> None:
    assert encode_value(value, DataType.FLOAT32, fmt) == wire(on_wire)


@pytest.mark.parametrize(("fmt", "value", "on_wire"), TABLE)
def test_manual_examples_decode(fmt: FloatFormat, value: float, on_wire: str) -> None:
    assert decode_value(wire(on_wire), DataType.FLOAT32, fmt) == pytest.approx(value, rel=1e-7)


def test_manual_fc03_response_example() -> None:
    # "00 03 10 42C80000 42C80000 42C80000 425D47AE": four floats, FP B
    data = bytes.fromhex("42C80000" * 3 + "425D47AE")
    words = [int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2)]
    values = [decode_value(words[i : i + 2], DataType.FLOAT32) for i in range(0, 8, 2)]
    assert values == pytest.approx([100.0, 100.0, 100.0, 55.32], rel=1e-7)


@pytest.mark.parametrize("fmt", list(FloatFormat))
def test_uint32_uses_the_same_word_order(fmt: FloatFormat) -> None:
    words = encode_value(0x11223344, DataType.UINT32, fmt)
    expected = {
        FloatFormat.FP_B: [0x1122, 0x3344],
        FloatFormat.FP_BB: [0x2211, 0x4433],
        FloatFormat.FP_L: [0x4433, 0x2211],
        FloatFormat.FP_LB: [0x3344, 0x1122],
    }[fmt]
    assert words == expected
    assert decode_value(words, DataType.UINT32, fmt) == 0x11223344


@pytest.mark.parametrize("fmt", list(FloatFormat))
@given(st.floats(width=32, allow_nan=False))
def test_float_round_trip(fmt: FloatFormat, value: float) -> None:
    assert decode_value(encode_value(value, DataType.FLOAT32, fmt), DataType.FLOAT32, fmt) == value


def test_nan_survives_the_wire() -> None:
    assert math.isnan(decode_value(encode_value(math.nan, DataType.FLOAT32), DataType.FLOAT32))


def test_integer_types_refuse_what_they_cannot_hold() -> None:
    with pytest.raises(ValueError, match="16-bit"):
        encode_value(70000, DataType.UINT16)
    with pytest.raises(ValueError, match="32-bit"):
        encode_value(1.5, DataType.UINT32)
    with pytest.raises(ValueError, match="takes 2 registers"):
        decode_value([1], DataType.FLOAT32)
