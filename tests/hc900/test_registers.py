from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hc900 import Access, DataType, MapError, Table, TagNotFound, ValueOutOfRange, builtin_map
from hc900.registers import loop_base, variable_address

REQUIRED = [
    "loop1.pv",
    "loop1.wsp",
    "loop1.out",
    "loop1.gain",
    "loop1.reset",
    "loop1.rate",
    "loop1.out_lo",
    "loop1.out_hi",
    "loop1.auto",
    "loop1.status",
    "loop1.rsp",
    "loop2.pv",
    "loop2.wsp",
    "loop2.out",
    "loop2.gain",
    "loop2.reset",
    "loop2.rate",
    "loop2.out_lo",
    "loop2.out_hi",
    "loop2.auto",
    "loop2.status",
    "loop2.rsp",
    "plant.time_s",
    "plant.scan_count",
    "plant.level_cm",
    "plant.inflow_lpm",
    "plant.outflow_lpm",
    "plant.pump_pct",
    "plant.outflow_valve_pct",
    "loop1.ktau",
    "loop1.tf",
    "loop1.dt_s",
    "loop1.safe_gain",
    "loop1.safe_reset",
    "loop1.safe_rate",
    "lab.watchdog_s",
    "lab.heartbeat",
    "lab.scan_last_ms",
    "lab.scan_max_ms",
    "lab.overruns",
]


@pytest.mark.parametrize("name", REQUIRED)
def test_required_tags_exist(name: str) -> None:
    assert name in builtin_map()


@pytest.mark.parametrize(
    ("suffix", "offset"),
    [
        ("pv", 0x00),
        ("rsp", 0x02),
        ("wsp", 0x04),
        ("out", 0x06),
        ("gain", 0x0C),
        ("reset", 0x10),
        ("rate", 0x12),
        ("out_lo", 0x3A),
        ("out_hi", 0x3C),
        ("auto", 0xBA),
        ("status", 0xBE),
    ],
)
@pytest.mark.parametrize("loop", [1, 2])
def test_loop_offsets_follow_the_fixed_map(loop: int, suffix: str, offset: int) -> None:
    assert builtin_map()[f"loop{loop}.{suffix}"].address == 0x0040 + (loop - 1) * 0x100 + offset


def test_manual_anchor_addresses() -> None:
    m = builtin_map()
    assert m["loop1.pv"].address == 0x0040  # register 65
    assert m["loop2.pv"].address == 0x0140
    assert m["loop1.auto"].type is DataType.UINT16
    assert loop_base(24) == 0x1740
    assert variable_address(1) == 0x18C0
    assert m["plant.time_s"].address == 0x18C0


def test_extras_live_in_the_variables_area() -> None:
    m = builtin_map()
    for tag in m:
        if tag.name.split(".")[0] in ("plant", "lab", "sample") and tag.table is Table.HOLDING:
            assert 0x18C0 <= tag.address < 0x18C0 + 1200
            assert (tag.address - 0x18C0) % 2 == 0


def test_field_signals_are_read_only_analog_inputs() -> None:
    m = builtin_map()
    for sig in ("level_cm", "inflow_lpm", "outflow_lpm", "pump_pct"):
        assert m[f"ai.{sig}"].access is Access.R
        assert 0x1800 <= m[f"ai.{sig}"].address < 0x18C0
        assert m[f"ai_in.{sig}"].table is Table.INPUT


def test_range_check_rejects_nan_inf_and_out_of_range() -> None:
    gain = builtin_map()["loop1.gain"]
    assert gain.check(4.0) == 4.0
    for bad in (math.nan, math.inf, -1.0, 0.05, 1001.0):
        with pytest.raises(ValueOutOfRange, match=r"loop1\.gain"):
            gain.check(bad)


def test_unknown_tag_suggests_close_names() -> None:
    with pytest.raises(TagNotFound, match=r"did you mean loop1\.gain"):
        builtin_map()["loop1.gian"]


def test_lookup_by_address_covers_both_words_of_a_float() -> None:
    m = builtin_map()
    assert m.at(Table.HOLDING, 0x004D) == (m["loop1.gain"], 1)
    assert m.at(Table.HOLDING, 0x0048) is None  # unmapped inside loop 1's area
    assert m.area_of(Table.HOLDING, 0x0048, 2) is not None
    assert m.area_of(Table.HOLDING, 0x0200, 1) is None


def test_json_schema() -> None:
    row = next(r for r in builtin_map().as_json() if r["name"] == "loop1.gain")
    assert row == {
        "name": "loop1.gain",
        "address": 0x4C,
        "table": "holding",
        "type": "float32",
        "access": "RW",
        "unit": "",
        "range": [0.1, 1000.0],
        "description": row["description"],
    }
    json.dumps(builtin_map().as_json())  # serialisable: no inf


def test_custom_toml_overrides_by_name_and_extends(tmp_path: Path) -> None:
    f = tmp_path / "site.toml"
    f.write_text(
        """
[[tag]]
name = "loop1.gain"
address = 0x4C
access = "RW"
range = [0.5, 20]
description = "site limit"

[[tag]]
name = "site.tank2_level"
address = 0x18C0
table = "holding"
description = "moved"
""".replace("0x18C0", str(0x18C0 + 2 * 99)),
        encoding="utf-8",
    )
    m = builtin_map().with_file(f)
    assert m["loop1.gain"].hi == 20
    assert m["site.tank2_level"].address == 0x18C0 + 198
    assert len(m) == len(builtin_map()) + 1


def test_custom_json_replace(tmp_path: Path) -> None:
    f = tmp_path / "only.json"
    f.write_text(
        json.dumps({"replace": True, "tag": [{"name": "loop1.pv", "address": 64, "unit": "cm"}]}),
        encoding="utf-8",
    )
    m = builtin_map().with_file(f)
    assert [t.name for t in m] == ["loop1.pv"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[[tag]]\nname = "loop1.x"\naddress = "nope"\n', r"tag\[0\]\.address"),
        ('[[tag]]\nname = "loop1.x"\naddress = 76\n', "overlap"),
        ('[[tag]]\nname = "loop1.x"\naddress = 512\n', "no mapped area"),
        ('[[tag]]\nname = "Bad Name"\naddress = 72\n', r"tag\[0\]\.name"),
        ("tags = 1\n", "unknown key"),
        ("[[tag]\n", "not valid"),
    ],
)
def test_bad_custom_maps_name_the_problem(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(MapError, match=message):
        builtin_map().with_file(f)


def test_a_float32_bound_is_the_same_bound_on_the_wire() -> None:
    """A client writing exactly lo = 0.02 sends float32 0.0199999996: both ends accept it."""
    from hc900 import builtin_map, decode_value, encode_value
    from hc900.codec import FloatFormat

    tag = builtin_map()["loop1.reset"]
    assert tag.lo == 0.02
    wire = decode_value(encode_value(0.02, tag.type, FloatFormat.FP_B), tag.type, FloatFormat.FP_B)
    assert wire < 0.02
    assert tag.check(0.02) == 0.02 and tag.check(wire) == wire
    with pytest.raises(ValueOutOfRange):
        tag.check(0.0199)
    with pytest.raises(ValueOutOfRange):
        builtin_map()["loop1.gain"].check(0.0999)  # lo 0.1, float32 0.100000001
    assert builtin_map()["loop1.gain"].check(0.1) == 0.1
    with pytest.raises(ValueOutOfRange):
        tag.check(1e300)  # beyond float32: out of range, not an overflow
