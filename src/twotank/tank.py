"""One tank rig as a user states it: the plant's constants, its instruments and where it runs.

A ``Tank`` is what ``plc-emulator serve --plant FILE.toml`` and ``[plc.plant]`` in lab.toml
hold, and what the family (``twotank.family``) samples. Beyond the plant's constants
(:class:`twotank.plant.PlantParams`) it has

- the level transmitter's span (``span_cm``, 0 .. span: the map's range, which the level PID's
  % are of; the tank is as tall as the span unless ``height_cm`` says otherwise);
- the operating level (``level_pct`` of the span), where the rig starts at rest and which the
  paper's setpoints move with (``training_setpoints``, ``evaluation_setpoints``);
- the outflow valve's opening and the level measurement's noise.

The flow transmitter is ranged to half the pump's capacity (0 .. f_max / 2), as on the paper's
rig (0-30 L/min of a 60 L/min pump): the flow loop's gain in % is then the same on every tank,
so its tuning is.

The defaults are the paper's rig. A file with an unknown field, a value outside its physical
range, or a tank that cannot hold its own operating level is refused with the field named
(:class:`TankInvalid`).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator

from twotank.plant import PlantParams

# The level transmitter's noise: white Gaussian on the measured level the loop samples, std
# 0.0075 cm (0.0075 % of the 0-100 cm span). Chosen so that SIMC Tc = 20 shows the paper's
# TV of 1.50 on the evaluation; see docs/design-notes.md ("Sensor noise") for the figures.
NOISE_CM = 0.0075

# The paper's setpoints on its rig (60 cm of a 100 cm span), as offsets in % of the span from
# the operating level: training 60 <-> 65 cm, evaluation 60, 65, 60, 63 cm from rest at 63.
TRAINING_OFFSETS_PCT = (5.0, 0.0)
EVALUATION_OFFSETS_PCT = (0.0, 5.0, 0.0, 3.0)
# How far up its output range the level loop may sit at the operating level: above this the
# flow loop has too little headroom for a setpoint step (the paper's rig: 35 %).
MAX_OPERATING_OUT_PCT = 80.0


class TankInvalid(ValueError):
    """A tank that cannot be: ``field`` names what is wrong (dotted, from the file's top)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class Tank(PlantParams):
    """A member of the family of two-tank rigs (defaults: the paper's rig)."""

    span_cm: float = Field(
        default=100.0, ge=10, le=1000, description="level transmitter's span (0 .. span), cm"
    )
    level_pct: float = Field(
        default=60.0, ge=5, le=95, description="operating level, % of the level span"
    )
    valve_pct: float = Field(
        default=100.0, ge=1, le=100, description="outflow valve opening, % (100 = as calibrated)"
    )
    noise_cm: float = Field(
        default=NOISE_CM,
        ge=0,
        le=5,
        description="level measurement noise std, cm (white, seeded; 0 = the noise-free rig)",
    )

    @model_validator(mode="before")
    @classmethod
    def _height_is_the_span(cls, data: Any) -> Any:
        if isinstance(data, dict) and "height_cm" not in data and "span_cm" in data:
            return {**data, "height_cm": data["span_cm"]}
        return data

    @model_validator(mode="after")
    def _holds_its_level(self) -> Tank:
        if self.height_cm < self.span_cm:
            raise ValueError(f"height_cm ({self.height_cm:g}) is below span_cm ({self.span_cm:g})")
        out = self.operating_out_pct
        if out > MAX_OPERATING_OUT_PCT:
            raise ValueError(
                f"f_max_lpm: a {self.f_max_lpm:g} L/min pump cannot hold the operating level "
                f"(level_pct {self.level_pct:g} of {self.span_cm:g} cm with valve_pct "
                f"{self.valve_pct:g}): the level loop would sit at {out:.0f} % of its output, "
                f"above {MAX_OPERATING_OUT_PCT:g} %"
            )
        return self

    @property
    def level_cm(self) -> float:
        """The operating level, cm."""
        return self.level_pct / 100.0 * self.span_cm

    @property
    def flow_span_lpm(self) -> float:
        """The flow transmitter's range, L/min (0 .. this)."""
        return self.f_max_lpm / 2.0

    @property
    def operating_out_pct(self) -> float:
        """The level loop's output at rest at the operating level, % of the flow span."""
        x = self.steady_state(self.level_cm, self.valve_pct)
        return 100.0 * x.inflow_lpm / self.flow_span_lpm

    def setpoint(self, offset_pct: float) -> float:
        """The operating level moved by ``offset_pct`` % of the span, cm."""
        return self.level_cm + offset_pct / 100.0 * self.span_cm

    @property
    def training_setpoints(self) -> list[float]:
        """The paper's training steps (60 <-> 65 cm on its rig), cm."""
        return [self.setpoint(o) for o in TRAINING_OFFSETS_PCT]

    @property
    def evaluation_setpoints(self) -> list[float]:
        """The paper's evaluation (60, 65, 60, 63 cm on its rig, from rest at 63), cm."""
        return [self.setpoint(o) for o in EVALUATION_OFFSETS_PCT]

    def level_gain(self) -> float:
        """The level's steady-state gain, cm per % of the flow span, at the operating level
        (the paper's rig: 3.44, its FOPDT K)."""
        x = self.steady_state(self.level_cm, self.valve_pct)
        # at rest q = k sqrt(l): dl/dq = 2 l / q, and 1 % of the flow span is span / 100 L/min
        return 2.0 * self.level_cm / x.outflow_lpm * self.flow_span_lpm / 100.0

    def level_gain_pct(self) -> float:
        """:meth:`level_gain` in the PID's units: % of the level span per % of output."""
        return self.level_gain() * 100.0 / self.span_cm

    def as_toml(self, comment: str = "") -> str:
        """This tank as a member file that ``Tank.from_file`` reads back exactly."""
        head = "".join(f"# {line}\n" for line in comment.splitlines())
        body = "".join(f"{k} = {_toml_value(v)}\n" for k, v in self.model_dump().items())
        return head + body

    @classmethod
    def from_data(cls, data: dict[str, Any], *, source: str = "plant") -> Tank:
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            msg = str(err["msg"]).removeprefix("Value error, ")
            raise TankInvalid(f"{source}.{loc}" if loc else source, msg) from exc

    @classmethod
    def from_file(cls, path: str | Path) -> Tank:
        """A member file (TOML: the fields at the top, or under ``[plant]``)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise TankInvalid(str(path), f"cannot read: {exc.strerror}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise TankInvalid(str(path), f"not valid TOML: {exc}") from exc
        if set(data) == {"plant"} and isinstance(data["plant"], dict):
            data = data["plant"]
        return cls.from_data(data, source=str(path))


def _toml_value(v: Any) -> str:
    if isinstance(v, float) and math.isfinite(v):
        return repr(v)
    return str(v)
