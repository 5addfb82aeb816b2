"""Test helpers: write tags through the register image exactly as a Modbus write would."""

from __future__ import annotations

from hc900 import encode_value
from hc900.registers import DataType
from plc_emulator.image import RegisterImage


def write_tag(image: RegisterImage, name: str, value: float) -> None:
    tag = image.map[name]
    words = (
        [int(value)] if tag.type is DataType.BIT else encode_value(value, tag.type, image.format)
    )
    image.write(tag.table, tag.address, words, single=tag.type is DataType.UINT16)
