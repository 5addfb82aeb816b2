"""The level loop's sample record, declared once: what the PLC latches, publishes and the HMI records.

At every level-loop sample the soft-PLC latches the values the loop used into one contiguous
block of Variables (30-45), so that one Modbus read is one consistent sample. Each field of
:class:`LevelSample` is one of those Variables, and the declaration here is the only one:

- the register map builds the ``sample.<field>`` Variables from it (number, unit, description,
  wire type);
- the soft-PLC's scan latches each field from its ``source``, the PLC's name for that value at
  the sample instant (a register-map tag, or ``loop1.u_hat``, which the map does not publish
  live);
- the HMI reads :data:`TAGS` as one block and builds a :class:`LevelSample` from it
  (:meth:`LevelSample.from_values`);
- the recorder's CSV row (``hmi_client.data.Row``) extends :class:`LevelSample`, so every field
  is a column of the same name and type.

A new field is one line here when it copies a value the PLC already has under a name. Its
Variable is the next free number (a published number never moves: 46 and 47 are taken, so the
next field is 48); the HMI still reads the block in one request, across such small gaps.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Literal

WireType = Literal["float32", "uint32"]


@dataclass(frozen=True)
class SampleField:
    """One field of the sample block: its Variable, what it latches, and how it is published."""

    name: str  # attribute of LevelSample and CSV column
    variable: int  # HC900 Variable number
    source: str  # the PLC's name for the value latched
    unit: str
    description: str
    wire: WireType  # how it sits in the registers
    kind: type  # int or float, in Python and in the CSV

    @property
    def tag(self) -> str:
        return f"sample.{self.name}"


@dataclass(frozen=True)
class _Var:
    """What a LevelSample field's annotation says about its Variable."""

    variable: int
    source: str
    unit: str
    description: str
    wire: WireType = "float32"


@dataclass(frozen=True, slots=True)
class LevelSample:
    """One level-loop sample as the PLC latched it (Variables 30-45)."""

    # fmt: off
    scan: Annotated[int, _Var(30, "plant.scan_count", "", "scan count at the level loop's last sample", "uint32")]
    pv: Annotated[float, _Var(31, "loop1.pv", "cm", "level the loop saw (measured, noise included)")]
    sp: Annotated[float, _Var(32, "loop1.wsp", "cm", "working setpoint of that sample")]
    out: Annotated[float, _Var(33, "loop1.out", "%", "output u after saturation")]
    u_hat: Annotated[float, _Var(34, "loop1.u_hat", "%", "output proposed before saturation")]
    gain: Annotated[float, _Var(35, "loop1.gain", "", "Gain in force")]
    reset: Annotated[float, _Var(36, "loop1.reset", "1/min", "Reset in force")]
    rate: Annotated[float, _Var(37, "loop1.rate", "min", "Rate in force")]
    ktau: Annotated[float, _Var(38, "loop1.ktau", "", "ktau in force")]
    auto: Annotated[int, _Var(39, "loop1.auto", "", "1 automatic, 0 manual")]
    episode: Annotated[int, _Var(40, "lab.episode", "", "lab.episode at that sample", "uint32")]
    flow_pv: Annotated[float, _Var(41, "plant.inflow_lpm", "L/min", "inflow at that sample")]
    pump_pct: Annotated[float, _Var(42, "plant.pump_pct", "%", "pump speed at that sample")]
    fallbacks: Annotated[int, _Var(43, "lab.fallback_count", "", "lab.fallback_count at that sample", "uint32")]
    valve_pct: Annotated[float, _Var(44, "plant.outflow_valve_pct", "%", "outflow valve opening at that sample")]
    flow_gain: Annotated[float, _Var(45, "loop2.gain", "", "flow loop Gain at that sample")]
    # fmt: on

    @classmethod
    def from_values(cls, values: Mapping[str, float]) -> LevelSample:
        """The sample in one read of :data:`TAGS` (``{"sample.scan": ..., ...}``)."""
        return cls(**{f.name: f.kind(values[f.tag]) for f in FIELDS})


def _fields() -> tuple[SampleField, ...]:
    hints = typing.get_type_hints(LevelSample, include_extras=True)
    out = []
    for f in dataclasses.fields(LevelSample):
        kind, var = typing.get_args(hints[f.name])
        out.append(SampleField(name=f.name, kind=kind, **dataclasses.asdict(var)))
    return tuple(out)


FIELDS: tuple[SampleField, ...] = _fields()
TAGS: tuple[str, ...] = tuple(f.tag for f in FIELDS)  # one contiguous block: one read
