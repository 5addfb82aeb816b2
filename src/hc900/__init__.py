"""The Honeywell HC900 device profile: register map as data, float word orders, tuning units.

Nothing here does I/O: the soft-PLC serves this profile and the HMI client reads it, so a
correction to the map (or a custom map for a real controller) is one edit in one place.
"""

from __future__ import annotations

from hc900.codec import FloatFormat, decode_value, encode_value
from hc900.errors import HC900Error, MapError, TagNotFound, ValueOutOfRange
from hc900.loop_tags import FLOW, LEVEL, LoopTags
from hc900.registers import Access, Area, DataType, RegisterMap, Table, Tag, builtin_map
from hc900.tuning import KTAU, TF, HC900Tuning, Tuning, ki_range, paper_start

__all__ = [
    "FLOW",
    "KTAU",
    "LEVEL",
    "TF",
    "Access",
    "Area",
    "DataType",
    "FloatFormat",
    "HC900Error",
    "HC900Tuning",
    "LoopTags",
    "MapError",
    "RegisterMap",
    "Table",
    "Tag",
    "TagNotFound",
    "Tuning",
    "ValueOutOfRange",
    "builtin_map",
    "decode_value",
    "encode_value",
    "ki_range",
    "paper_start",
]
