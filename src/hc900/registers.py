"""The register map as data: one table of tags that the PLC serves and the HMI reads.

Addresses are 0-based protocol addresses (the manual's register number minus one). The fixed
HC900 loop layout puts loop n at ``0x0040 + (n-1)*0x100``; what the HC900 has no register for
(plant clock, scan statistics, ktau, Tf, safe gains, watchdog, perturbations) lives in the
Variables area at ``0x18C0 + 2(n-1)``. A custom map file (TOML or JSON) replaces or extends this
table for a real controller configured differently.
"""

from __future__ import annotations

import difflib
import enum
import itertools
import json
import math
import struct
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hc900 import sample
from hc900.errors import MapError, TagNotFound, ValueOutOfRange
from hc900.tuning import HC900_RESET_RANGE


class Table(enum.StrEnum):
    """Modbus data table a tag lives in."""

    HOLDING = "holding"  # FC03 read, FC06/FC16 write
    INPUT = "input"  # FC04 read
    COIL = "coil"  # FC01 read, FC05 write
    DISCRETE = "discrete"  # FC02 read


class DataType(enum.StrEnum):
    """How a tag's value sits on the wire."""

    FLOAT32 = "float32"
    UINT32 = "uint32"
    UINT16 = "uint16"
    BIT = "bit"

    @property
    def words(self) -> int:
        """Registers (or bits) one value occupies."""
        return 2 if self in (DataType.FLOAT32, DataType.UINT32) else 1


class Access(enum.StrEnum):
    """R: read only; RW: read and write."""

    R = "R"
    RW = "RW"


_BIT_TABLES = (Table.COIL, Table.DISCRETE)


class Tag(BaseModel):
    """One named value of the controller."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(
        description="dotted tag name, e.g. loop1.pv", pattern=r"^[a-z0-9_]+(\.[a-z0-9_]+)+$"
    )
    address: int = Field(ge=0, le=0xFFFF, description="0-based protocol address of the first word")
    table: Table = Field(default=Table.HOLDING, description="Modbus table")
    type: DataType = Field(default=DataType.FLOAT32, description="wire type")
    access: Access = Field(default=Access.R, description="R or RW")
    unit: str = Field(default="", description="engineering unit, empty when dimensionless")
    lo: float = Field(default=-math.inf, description="lowest value a write may carry")
    hi: float = Field(default=math.inf, description="highest value a write may carry")
    description: str = Field(default="", description="what the value means")

    @model_validator(mode="after")
    def _consistent(self) -> Tag:
        if self.lo > self.hi:
            raise ValueError(f"{self.name}: lo {self.lo} > hi {self.hi}")
        if (self.table in _BIT_TABLES) != (self.type is DataType.BIT):
            raise ValueError(f"{self.name}: type bit goes with the coil and discrete tables only")
        if self.table in (Table.INPUT, Table.DISCRETE) and self.access is Access.RW:
            raise ValueError(f"{self.name}: the {self.table} table is read only")
        return self

    @property
    def words(self) -> int:
        """Registers (or bits) the tag occupies."""
        return self.type.words

    @property
    def end(self) -> int:
        """Address one past the tag's last word."""
        return self.address + self.words

    @property
    def writable(self) -> bool:
        return self.access is Access.RW

    def check(self, value: float) -> float:
        """Return ``value`` if this tag accepts it, else raise ValueOutOfRange. A float32 tag
        compares as float32, the wire's precision: 0.02 written by a client arrives as
        0.0199999996, which is that bound on the wire, not below it."""
        v, lo, hi = value, self.lo, self.hi
        if self.type is DataType.FLOAT32:
            v, lo, hi = f32(value), f32(lo), f32(hi)
        if not math.isfinite(value) or not lo <= v <= hi:
            raise ValueOutOfRange(self.name, value, self.lo, self.hi, self.unit)
        if self.type in (DataType.UINT16, DataType.UINT32, DataType.BIT) and value != int(value):
            raise ValueOutOfRange(self.name, value, self.lo, self.hi, self.unit)
        return value

    def as_json(self) -> dict[str, Any]:
        """The tag as plain JSON (the `plc-emulator registers --json` schema)."""
        return {
            "name": self.name,
            "address": self.address,
            "table": self.table.value,
            "type": self.type.value,
            "access": self.access.value,
            "unit": self.unit,
            "range": [_json_num(self.lo), _json_num(self.hi)],
            "description": self.description,
        }


def _json_num(x: float) -> float | None:
    return x if math.isfinite(x) else None


class Area(BaseModel):
    """A mapped address range: unmapped words inside it read as zeros, like the HC900."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(description="what the area holds")
    table: Table
    start: int = Field(ge=0, le=0xFFFF, description="first address")
    end: int = Field(ge=0, le=0xFFFF, description="last address, inclusive")

    @model_validator(mode="after")
    def _ordered(self) -> Area:
        if self.end < self.start:
            raise ValueError(f"area {self.name}: end before start")
        return self

    def contains(self, table: Table, first: int, count: int) -> bool:
        return table == self.table and self.start <= first and first + count - 1 <= self.end


class RegisterMap:
    """An immutable, validated collection of tags and the areas they live in."""

    def __init__(self, tags: Iterable[Tag], areas: Iterable[Area]) -> None:
        self.tags: tuple[Tag, ...] = tuple(tags)
        self.areas: tuple[Area, ...] = tuple(areas)
        self._by_name: dict[str, Tag] = {}
        for tag in self.tags:
            if tag.name in self._by_name:
                raise MapError(f"tag {tag.name} defined twice")
            self._by_name[tag.name] = tag
            if not any(a.contains(tag.table, tag.address, tag.words) for a in self.areas):
                raise MapError(
                    f"{tag.name} at {tag.table} 0x{tag.address:04X} lies in no mapped area"
                )
        for table in Table:
            ordered = sorted(self.in_table(table), key=lambda t: t.address)
            for prev, nxt in itertools.pairwise(ordered):
                if nxt.address < prev.end:
                    raise MapError(f"{prev.name} and {nxt.name} overlap at 0x{nxt.address:04X}")

    def __iter__(self) -> Iterator[Tag]:
        return iter(self.tags)

    def __len__(self) -> int:
        return len(self.tags)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> Tag:
        try:
            return self._by_name[name]
        except KeyError:
            close = difflib.get_close_matches(name, list(self._by_name), n=3)
            raise TagNotFound(name, suggestions=close) from None

    def in_table(self, table: Table) -> list[Tag]:
        return [t for t in self.tags if t.table is table]

    @cached_property
    def _word_index(self) -> dict[tuple[Table, int], tuple[Tag, int]]:
        index: dict[tuple[Table, int], tuple[Tag, int]] = {}
        for tag in self.tags:
            for k in range(tag.words):
                index[(tag.table, tag.address + k)] = (tag, k)
        return index

    def at(self, table: Table, address: int) -> tuple[Tag, int] | None:
        """The tag covering ``address`` and the word's offset in it, or None if unmapped."""
        return self._word_index.get((table, address))

    def area_of(self, table: Table, first: int, count: int) -> Area | None:
        """The area that holds all of ``first .. first+count-1``, or None."""
        for area in self.areas:
            if area.contains(table, first, count):
                return area
        return None

    def pv_span(self, loop: str) -> tuple[float, float]:
        """The PV range of ``loop`` (``loopN.pv``'s lo..hi): the PID computes in % of it."""
        tag = self[f"{loop}.pv"]
        if not (math.isfinite(tag.lo) and math.isfinite(tag.hi) and tag.hi > tag.lo):
            raise MapError(f"{tag.name}: lo..hi must be the transmitter's finite range")
        return tag.lo, tag.hi

    def pv_unit(self, loop: str) -> str:
        """The engineering unit of ``loop``'s PV ("%" where the map names none): what a model
        fitted to it has K in."""
        return self[f"{loop}.pv"].unit or "%"

    def with_pv_range(self, loop: str, lo: float, hi: float) -> RegisterMap:
        """This map with ``loop``'s transmitter ranged ``lo .. hi`` (PV units): its PV's range,
        and room for setpoints up to ``hi``. What a tank of another span serves."""
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise MapError(f"{loop}.pv: the range {lo:g}..{hi:g} is not a finite lo < hi")
        pv = self[f"{loop}.pv"]
        new = {pv.name: pv.model_copy(update={"lo": lo, "hi": hi})}
        for field in ("rsp", "wsp", "sp_lo", "sp_hi"):
            name = f"{loop}.{field}"
            if name in self and self[name].hi < hi:
                new[name] = self[name].model_copy(update={"hi": hi})
        if all(new[n] == self[n] for n in new):
            return self
        return RegisterMap([new.get(t.name, t) for t in self.tags], list(self.areas))

    def overlay_on(self, base: RegisterMap) -> dict[str, Any]:
        """The map file (``with_data``'s form) that turns ``base`` into this map: the tags this
        one changes or adds (a tank's spans, for ``hmi-client --map``)."""
        changed = [t.as_json() for t in self.tags if t.name not in base or base[t.name] != t]
        return {"replace": False, "tag": changed}

    def as_json(self) -> list[dict[str, Any]]:
        return [t.as_json() for t in self.tags]

    # ----- custom maps -----------------------------------------------------------------
    def merged(
        self, tags: Iterable[Tag], areas: Iterable[Area] = (), *, replace: bool
    ) -> RegisterMap:
        """A new map with ``tags`` replacing same-named tags (or replacing the whole map)."""
        new_tags = list(tags)
        if replace:
            return RegisterMap(new_tags, list(areas) or self.areas)
        names = {t.name for t in new_tags}
        kept = [t for t in self.tags if t.name not in names]
        return RegisterMap(kept + new_tags, list(self.areas) + list(areas))

    def with_file(self, path: str | Path) -> RegisterMap:
        """Apply a custom map file (TOML or JSON) to this map.

        The file holds ``replace = false`` (default: extend and override by name) or ``true``
        (the file is the whole map), a list ``tag`` of tag tables and optionally a list ``area``.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
            data: Mapping[str, Any] = (
                json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
            )
        except OSError as exc:
            raise MapError(f"cannot read map file {path}: {exc.strerror}") from exc
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            raise MapError(
                f"map file {path} is not valid {path.suffix[1:] or 'TOML'}: {exc}"
            ) from exc
        return self.with_data(data, source=str(path))

    def with_data(self, data: Mapping[str, Any], *, source: str = "map") -> RegisterMap:
        unknown = set(data) - {"replace", "tag", "area"}
        if unknown:
            raise MapError(f"{source}: unknown key(s) {', '.join(sorted(unknown))}")
        replace = data.get("replace", False)
        if not isinstance(replace, bool):
            raise MapError(f"{source}: replace must be true or false")
        tags = [
            _parse(Tag, raw, f"{source}: tag[{i}]") for i, raw in enumerate(data.get("tag", []))
        ]
        areas = [
            _parse(Area, raw, f"{source}: area[{i}]") for i, raw in enumerate(data.get("area", []))
        ]
        return self.merged(tags, areas, replace=replace)


def _parse(model: type[Tag] | type[Area], raw: Any, where: str) -> Any:
    if not isinstance(raw, Mapping):
        raise MapError(f"{where} must be a table")
    raw = dict(raw)
    if "range" in raw:
        lo, hi = raw.pop("range")
        raw["lo"] = -math.inf if lo is None else lo
        raw["hi"] = math.inf if hi is None else hi
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "value"
        raise MapError(f"{where}.{field}: {err['msg']}") from exc


# ----- the built-in HC900 profile ----------------------------------------------------------
LOOP_BASE = 0x0040
LOOP_STRIDE = 0x0100
LOOP_SIZE = 0xC0
AI_FC03_BASE = 0x1800  # legacy rack-1 analog inputs readable with FC03
AI_FC04_BASE = 0x07D0  # firmware 2.4+: rack-1 analog inputs in the input table (register 2001)
VARIABLE_BASE = 0x18C0
VARIABLE_COUNT = 600

LoopRole = Literal["level", "flow"]


def loop_base(n: int) -> int:
    """Protocol address of loop ``n``'s first register (loops 1..24)."""
    if not 1 <= n <= 24:
        raise ValueError("fixed-map loops are 1..24")
    return LOOP_BASE + (n - 1) * LOOP_STRIDE


def variable_address(n: int) -> int:
    """Protocol address of Variable ``n`` (1..600)."""
    if not 1 <= n <= VARIABLE_COUNT:
        raise ValueError("variables are 1..600")
    return VARIABLE_BASE + 2 * (n - 1)


def _loop_tags(
    n: int,
    *,
    pv_unit: str,
    pv_hi: float,
    out_unit: str,
    what: str,
    pv_range: tuple[float, float] = (-math.inf, math.inf),
) -> list[Tag]:
    b = loop_base(n)
    p = f"loop{n}"

    def t(
        off: int,
        name: str,
        desc: str,
        *,
        access: Access = Access.R,
        unit: str = "",
        lo: float = -math.inf,
        hi: float = math.inf,
        dtype: DataType = DataType.FLOAT32,
    ) -> Tag:
        return Tag(
            name=f"{p}.{name}",
            address=b + off,
            type=dtype,
            access=access,
            unit=unit,
            lo=lo,
            hi=hi,
            description=desc,
        )

    rw = Access.RW
    return [
        t(
            0x00,
            "pv",
            f"process variable: {what}"
            + "; lo..hi: the transmitter's range, which the PID's % are of",
            unit=pv_unit,
            lo=pv_range[0],
            hi=pv_range[1],
        ),
        t(0x02, "rsp", "remote setpoint (cascade input)", access=rw, unit=pv_unit, lo=0, hi=pv_hi),
        t(
            0x04,
            "wsp",
            "working setpoint; a write changes the local setpoint",
            access=rw,
            unit=pv_unit,
            lo=0,
            hi=pv_hi,
        ),
        t(
            0x06,
            "out",
            f"output ({out_unit}); writable in manual only",
            access=rw,
            unit="%",
            lo=0,
            hi=100,
        ),
        t(0x0C, "gain", "Gain #1: % output per % PV (PB = 100/gain)", access=rw, lo=0.1, hi=1000),
        t(0x0E, "direction", "0.0 direct acting, 1.0 reverse acting"),
        t(
            0x10,
            "reset",
            "Reset #1, repeats/min (ki = gain*reset/60)",
            access=rw,
            unit="1/min",
            lo=HC900_RESET_RANGE[0],
            hi=HC900_RESET_RANGE[1],
        ),
        t(
            0x12,
            "rate",
            "Rate #1, minutes (kd = gain*rate*60); the emulator accepts 0-10 min, an "
            "HC900 0 or 0.1-10",
            access=rw,
            unit="min",
            lo=0,
            hi=10,
        ),
        t(0x28, "cycle_s", "loop sample time", unit="s"),
        t(0x34, "sp_lo", "setpoint low limit", access=rw, unit=pv_unit, lo=0, hi=pv_hi),
        t(0x36, "sp_hi", "setpoint high limit", access=rw, unit=pv_unit, lo=0, hi=pv_hi),
        t(0x3A, "out_lo", "output low limit", access=rw, unit="%", lo=0, hi=100),
        t(0x3C, "out_hi", "output high limit", access=rw, unit="%", lo=0, hi=100),
        t(0x4A, "dev", "deviation SP - PV", unit=pv_unit),
        t(
            0xBA,
            "auto",
            "1 = automatic, 0 = manual (bumpless both ways)",
            access=rw,
            lo=0,
            hi=1,
            dtype=DataType.UINT16,
        ),
        t(
            0xBC,
            "remote",
            "setpoint source: 0 local SP, 1 remote SP",
            access=rw,
            lo=0,
            hi=1,
            dtype=DataType.UINT16,
        ),
        t(
            0xBE,
            "status",
            "bits: 0 auto, 1 SP2, 2 remote SP, 3 tune set 2, 4 IMAN, 5 LO",
            dtype=DataType.UINT16,
        ),
    ]


# Variables: (n, name, description, access, unit, lo, hi, type). Numbers are fixed once
# published: a real HC900 configured for this lab would hold them in the same places.
U32 = 2**32 - 1


def _wire_range(wire: str) -> tuple[float, float]:
    """A latched sample field's (lo, hi): a counter's unsigned range, or any float."""
    return (0, U32) if wire == "uint32" else (-math.inf, math.inf)


# fmt: off
_VARIABLES: list[tuple[int, str, str, Access, str, float, float, DataType]] = [
    (1, "plant.time_s", "plant time since start (display; use scan_count for keys)", Access.R, "s", -math.inf, math.inf, DataType.FLOAT32),
    (2, "plant.scan_count", "scans since start; plant time = scan_count * scan_ms", Access.R, "", 0, U32, DataType.UINT32),
    (3, "plant.level_cm", "true level in the top tank", Access.R, "cm", -math.inf, math.inf, DataType.FLOAT32),
    (4, "plant.inflow_lpm", "inflow to the top tank", Access.R, "L/min", -math.inf, math.inf, DataType.FLOAT32),
    (5, "plant.outflow_lpm", "outflow from the top tank", Access.R, "L/min", -math.inf, math.inf, DataType.FLOAT32),
    (6, "plant.pump_pct", "pump speed", Access.R, "%", -math.inf, math.inf, DataType.FLOAT32),
    (7, "plant.outflow_valve_pct", "outflow valve opening (perturbation; 100 = as calibrated)", Access.RW, "%", 0, 100, DataType.FLOAT32),
    (8, "plant.noise_cm", "std. dev. of measurement noise on the level", Access.RW, "cm", 0, 5, DataType.FLOAT32),
    (9, "loop1.ktau", "level loop anti-windup gain ktau", Access.RW, "", 0, 1, DataType.FLOAT32),
    (10, "loop1.tf", "level loop derivative filter coefficient Tf", Access.RW, "", 0, 1, DataType.FLOAT32),
    (11, "loop1.dt_s", "level loop sample time (whole scans)", Access.RW, "s", 0.01, 60, DataType.FLOAT32),
    (12, "loop1.safe_gain", "safe Gain the level loop falls back to", Access.RW, "", 0.1, 1000, DataType.FLOAT32),
    (13, "loop1.safe_reset", "safe Reset", Access.RW, "1/min", *HC900_RESET_RANGE, DataType.FLOAT32),
    (14, "loop1.safe_rate", "safe Rate", Access.RW, "min", 0, 10, DataType.FLOAT32),
    (15, "loop2.ktau", "flow loop anti-windup gain ktau", Access.RW, "", 0, 1, DataType.FLOAT32),
    (16, "loop2.tf", "flow loop derivative filter coefficient Tf", Access.RW, "", 0, 1, DataType.FLOAT32),
    (17, "loop2.dt_s", "flow loop sample time (whole scans)", Access.RW, "s", 0.01, 60, DataType.FLOAT32),
    (18, "lab.watchdog_s", "heartbeat timeout in plant seconds; 0 = watchdog off", Access.RW, "s", 0, 86400, DataType.FLOAT32),
    (19, "lab.heartbeat", "any write restarts the watchdog; clients write a counter", Access.RW, "", -math.inf, math.inf, DataType.FLOAT32),
    (20, "lab.fallback_count", "times the level loop fell back to its safe gains", Access.R, "", 0, U32, DataType.UINT32),
    (21, "lab.episode", "episode id written by the HMI (0 between episodes), recorded with the data", Access.RW, "", 0, U32, DataType.UINT32),
    (22, "lab.scan_ms", "scan period in plant time", Access.R, "ms", -math.inf, math.inf, DataType.FLOAT32),
    (23, "lab.speed", "plant seconds per wall second; 0 = as fast as possible", Access.R, "", -math.inf, math.inf, DataType.FLOAT32),
    (24, "lab.scan_last_ms", "wall time the last scan took", Access.R, "ms", -math.inf, math.inf, DataType.FLOAT32),
    (25, "lab.scan_max_ms", "longest scan since start", Access.R, "ms", -math.inf, math.inf, DataType.FLOAT32),
    (26, "lab.overruns", "scans that started later than one period after their deadline", Access.R, "", 0, U32, DataType.UINT32),
    (27, "lab.agent_ack", "last episode the agent has trained on and answered with gains (hmi_client.episodes)", Access.RW, "", 0, U32, DataType.UINT32),
    (28, "lab.hold_at_scan", "emulator only: scan until scan_count reaches this, then hold (0 = run freely); lets an HMI step the plant in lockstep at any speed", Access.RW, "", 0, U32, DataType.UINT32),
    (29, "lab.agent_hello", "a fresh number the HMI writes when it waits for an agent (hmi_client.episodes)", Access.RW, "", 0, U32, DataType.UINT32),
    *[  # the level loop's last sample, latched as one block: declared in hc900.sample
        (f.variable, f.tag, f.description, Access.R, f.unit, *_wire_range(f.wire),
         DataType(f.wire))
        for f in sample.FIELDS
    ],
    (46, "lab.explore_pct", "emulator only: std of a seeded random step (clipped at 3 std) added to each level-loop output increment in automatic, an agent's action exploration (0 = none; on an HC900, a summer after the PID block with external reset feedback)", Access.RW, "%", 0, 5, DataType.FLOAT32),
    (47, "lab.agent_ready", "the hello the agent last answered, written once its gains are in force (hmi_client.episodes)", Access.RW, "", 0, U32, DataType.UINT32),
    (48, "lab.seed", "emulator only: seed of the measurement noise and of the exploration steps; a write reseeds both from the next scan on (a Gymnasium reset(seed=...))", Access.RW, "", 0, U32, DataType.UINT32),
    (49, "lab.reset_rig", "emulator only: a write of 1 puts the plant and both loops' inner states back at rest at the initial level from the next scan on, the scan count going on (a Gymnasium reset); reads 0", Access.RW, "", 0, 1, DataType.UINT32),
]
# fmt: on


def f32(x: float) -> float:
    """``x`` as the nearest float32 (beyond float32's range, an infinity)."""
    if not math.isfinite(x) or abs(x) > F32_MAX:
        return math.copysign(math.inf, x) if not math.isnan(x) else x
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


F32_MAX = 3.4028234663852886e38


def _builtin_tags() -> list[Tag]:
    tags = _loop_tags(
        1,
        pv_unit="cm",
        pv_hi=100,
        out_unit="flow setpoint, % of flow span",
        what="measured level",
        pv_range=(0.0, 100.0),
    )
    tags += _loop_tags(
        2,
        pv_unit="L/min",
        pv_hi=1000,
        out_unit="pump speed",
        what="inflow to the top tank",
        pv_range=(0.0, 30.0),
    )
    for n, name, desc, access, unit, lo, hi, dtype in _VARIABLES:
        tags.append(
            Tag(
                name=name,
                address=variable_address(n),
                type=dtype,
                access=access,
                unit=unit,
                lo=lo,
                hi=hi,
                description=f"Variable {n}: {desc}",
            )
        )
    field = [
        ("level_cm", "cm", "measured level (loop 1 PV)"),
        ("inflow_lpm", "L/min", "inflow"),
        ("outflow_lpm", "L/min", "outflow"),
        ("pump_pct", "%", "pump speed"),
    ]
    for i, (sig, unit, desc) in enumerate(field):
        tags.append(
            Tag(
                name=f"ai.{sig}",
                address=AI_FC03_BASE + 2 * i,
                unit=unit,
                description=f"AI {i + 1} (FC03): {desc}",
            )
        )
        tags.append(
            Tag(
                name=f"ai_in.{sig}",
                address=AI_FC04_BASE + 2 * i,
                table=Table.INPUT,
                unit=unit,
                description=f"AI {i + 1} (FC04, input registers): {desc}",
            )
        )
    bit = DataType.BIT
    tags += [
        Tag(
            name="plant.pump_run",
            address=0,
            table=Table.COIL,
            type=bit,
            access=Access.RW,
            lo=0,
            hi=1,
            description="DO 1: pump enable; off stops the pump",
        ),
        Tag(
            name="lab.fallback",
            address=1,
            table=Table.COIL,
            type=bit,
            access=Access.RW,
            lo=0,
            hi=1,
            description="DO 2: write on to switch the level loop to its safe gains "
            "now (reads back off once applied)",
        ),
        Tag(
            name="plant.level_high",
            address=0,
            table=Table.DISCRETE,
            type=bit,
            description="DI 1: level at or above 95 % of the tank height",
        ),
        Tag(
            name="plant.level_low",
            address=1,
            table=Table.DISCRETE,
            type=bit,
            description="DI 2: level at or below 5 cm",
        ),
        Tag(
            name="lab.watchdog_tripped",
            address=2,
            table=Table.DISCRETE,
            type=bit,
            description="DI 3: no heartbeat within lab.watchdog_s; safe gains in force",
        ),
    ]
    return tags


def _builtin_areas() -> list[Area]:
    areas = [
        Area(
            name=f"loop {n}",
            table=Table.HOLDING,
            start=loop_base(n),
            end=loop_base(n) + LOOP_SIZE - 1,
        )
        for n in (1, 2)
    ]
    areas += [
        Area(
            name="analog inputs (FC03)",
            table=Table.HOLDING,
            start=AI_FC03_BASE,
            end=VARIABLE_BASE - 1,
        ),
        Area(
            name="variables",
            table=Table.HOLDING,
            start=VARIABLE_BASE,
            end=VARIABLE_BASE + 2 * VARIABLE_COUNT - 1,
        ),
        Area(
            name="analog inputs (FC04)",
            table=Table.INPUT,
            start=AI_FC04_BASE,
            end=AI_FC04_BASE + 510,
        ),
        Area(name="digital outputs", table=Table.COIL, start=0, end=15),
        Area(name="digital inputs", table=Table.DISCRETE, start=0, end=15),
    ]
    return areas


_BUILTIN: RegisterMap | None = None


def builtin_map() -> RegisterMap:
    """The lab's HC900 map (built once)."""
    global _BUILTIN
    if _BUILTIN is None:
        _BUILTIN = RegisterMap(_builtin_tags(), _builtin_areas())
    return _BUILTIN
