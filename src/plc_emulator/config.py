"""The soft-PLC's configuration: the ``[plc]`` section of lab.toml, env ``TANKLAB_PLC_*``, flags."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from pydantic import ConfigDict, Field, ValidationError, model_validator

from hc900 import FloatFormat, Tuning, paper_start
from labcore.speed import Speed
from labcore.tls import TlsSettings
from twotank.best import safe_start
from twotank.cascade import FLOW_AS_FOUND
from twotank.tank import NOISE_CM, Tank

__all__ = ["NOISE_CM", "EmulatorConfig", "LoopConfig"]


class LoopConfig(Tuning):
    """Start-up tuning (a :class:`hc900.Tuning`: kp, ki, kd, ktau, tf, in per-second units as
    in the paper) and the settings of one loop."""

    dt_s: float = Field(gt=0, description="sample time, s (a whole number of scans)")
    sp: float = Field(
        default=0.0, ge=0, description="local setpoint, PV units (level loop: 0 = the start level)"
    )
    out_lo: float = Field(default=0.0, ge=0, le=100, description="output low limit, %")
    out_hi: float = Field(default=100.0, ge=0, le=100, description="output high limit, %")
    auto: bool = Field(default=True, description="start in automatic")

    @model_validator(mode="after")
    def _limits(self) -> LoopConfig:
        if self.out_lo >= self.out_hi:
            raise ValueError("out_lo must be below out_hi")
        return self


_START = paper_start(4.0)  # the paper's starting tuning: the level loop's, and its safe gains


def _level_default() -> LoopConfig:
    return LoopConfig(kp=_START.kp, ki=_START.ki, kd=_START.kd, dt_s=1.0)


def _flow_default() -> LoopConfig:
    g = FLOW_AS_FOUND  # the paper's flow controller "as found"
    return LoopConfig(kp=g.kp, ki=g.ki, kd=g.kd, ktau=g.ktau, tf=g.tf, dt_s=0.1)


@functools.lru_cache(maxsize=64)
def _member_start(tank_json: str) -> Tuning:
    """``twotank.best.safe_start`` of a tank (a step test on the batch: once per tank)."""
    return safe_start(Tank.model_validate_json(tank_json))


def _is_the_papers_rig(tank: Tank) -> bool:
    """Is ``tank`` the paper's rig (its plant; the operating point, valve and noise aside)?"""
    skip = {"valve_pct", "noise_cm"}
    return tank.model_dump(exclude=skip) == Tank().model_dump(exclude=skip)


class EmulatorConfig(TlsSettings):
    """Everything the soft-PLC runs with."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field(default="127.0.0.1", description="address to listen on")
    port: int = Field(
        default=5020,
        ge=0,
        le=65535,
        description="Modbus/TCP port (0 = any free port; with TLS the default is 802)",
    )
    unit: int = Field(default=1, ge=1, le=247, description="Modbus unit id answered (and 0)")
    float_format: FloatFormat = Field(default=FloatFormat.FP_B, description="32-bit word order")
    scan_ms: float = Field(
        default=100.0, gt=0, le=10_000, description="scan period, ms of plant time"
    )
    speed: Speed = Field(
        default=1.0, description="plant seconds per wall second, or 'max' for as fast as possible"
    )
    seed: int | None = Field(default=None, ge=0, description="noise seed; none = fresh, logged")
    # The three below default to the tank's (``plant``): its operating level, valve and noise.
    initial_level_cm: float = Field(
        default=60.0, ge=0, description="level at start, cm (at rest; default: the tank's)"
    )
    valve_pct: float = Field(
        default=100.0, ge=0, le=100, description="outflow valve opening, % (default: the tank's)"
    )
    noise_cm: float = Field(
        default=NOISE_CM,
        ge=0,
        le=5,
        description="level measurement noise std, cm (white, seeded; 0 = the exact noise-free "
        "rig; default: the tank's)",
    )
    watchdog_s: float = Field(default=0.0, ge=0, description="heartbeat timeout, plant s; 0 = off")
    start_held: bool = Field(
        default=False,
        description="hold after the first scan until a client writes lab.hold_at_scan (lockstep runs)",
    )
    realtime: int = Field(
        default=0,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the paced scan (Linux, root or CAP_SYS_NICE; "
        "0 = the normal scheduler)",
    )
    trace_marker: Path | None = Field(
        default=None,
        description="a file each overrun is written to as a line, when it is counted (on "
        "Linux /sys/kernel/tracing/trace_marker: the kernel's trace then shows what ran on the "
        "PLC's CPU while the scan was late; bench.overrun_probe --trace reads it)",
    )
    level: LoopConfig = Field(default_factory=_level_default, description="loop 1 (level)")
    flow: LoopConfig = Field(default_factory=_flow_default, description="loop 2 (flow)")
    safe: Tuning = Field(
        default=_START,
        description="level loop safe gains, which the PLC falls back to (Gain, Reset and Rate; "
        "the loop's ktau and Tf stay). Default: the start-up ones, the paper's kp = 4 on its "
        "rig; on any other tank SIMC Tc = 2 theta from its own step test "
        "(twotank.best.safe_start)",
    )
    plant: Tank = Field(
        default_factory=Tank,
        description="the tank rig: plant constants, spans, operating level (a member file: "
        "plc-emulator serve --plant FILE.toml)",
    )
    map_file: Path | None = Field(default=None, description="custom register map (TOML/JSON)")

    @model_validator(mode="before")
    @classmethod
    def _tank_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        plant = data.get("plant", {})
        try:
            tank = plant if isinstance(plant, Tank) else Tank.model_validate(plant)
        except ValidationError:
            return data  # the field's own validation names what is wrong
        out = {**data, "plant": tank}  # validated once, here
        if not _is_the_papers_rig(tank) and "level" not in data and "safe" not in data:
            # a member starts on, and falls back to, a tuning from its own step test
            g = _member_start(tank.model_dump_json(exclude={"noise_cm"}))
            out["level"] = LoopConfig(**g.model_dump(), dt_s=1.0)
            out["safe"] = g
        for name, value in (
            ("initial_level_cm", tank.level_cm),
            ("valve_pct", tank.valve_pct),
            ("noise_cm", tank.noise_cm),
        ):
            if out.get(name) is None:
                out[name] = value
        return out

    @model_validator(mode="after")
    def _checks(self) -> EmulatorConfig:
        for name, loop in (("level", self.level), ("flow", self.flow)):
            scans = loop.dt_s * 1000.0 / self.scan_ms
            if scans < 1 - 1e-9 or abs(scans - round(scans)) > 1e-6:
                raise ValueError(
                    f"{name}.dt_s must be a whole number of scans of {self.scan_ms:g} ms"
                )
        for law in ("ktau", "tf"):
            if law in self.safe.model_fields_set and getattr(self.safe, law) != getattr(
                self.level, law
            ):
                raise ValueError(
                    f"safe.{law}: the safe gains are Gain, Reset and Rate; the loop keeps its own "
                    f"{law} (set level.{law})"
                )
        if self.realtime and self.max_speed:
            raise ValueError(
                "realtime: a PLC at speed max never sleeps, so it would only starve the machine;"
                " give a speed"
            )
        return self

    @property
    def level_sp_cm(self) -> float:
        """The level loop's local setpoint at start, cm."""
        return self.level.sp if self.level.sp > 0 else self.initial_level_cm

    @property
    def max_speed(self) -> bool:
        return self.speed == "max"
