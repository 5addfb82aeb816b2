"""What an experiment is: the schema of ``EXPERIMENT.toml`` and its loader.

An experiment is a list of phases; each phase steps the level setpoint through ``setpoints``
(one episode per step, ``cycles`` times), or, open loop, steps loop 1's output by
``output_steps`` from where it was, or runs a relay test (``relay``). Perturbations (outflow
valve, flow-loop gain factor, noise, an output constraint) apply for a phase and are undone
after it.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hc900 import Tuning
from hmi_client.errors import HmiError


class Perturbation(BaseModel):
    """Changes to the rig for one phase (undone after it); None leaves a setting alone."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    valve_pct: float | None = Field(
        default=None, ge=0, le=100, description="outflow valve opening, %"
    )
    valve_factor: float | None = Field(
        default=None, gt=0, le=2, description="multiplies the outflow valve's opening (a load "
        "change on any tank, whatever its calibrated opening)"
    )
    flow_gain_factor: float | None = Field(
        default=None, gt=0, le=10, description="multiplies the flow loop's Gain"
    )
    noise_cm: float | None = Field(
        default=None, ge=0, le=5, description="level measurement noise std, cm"
    )
    level_out_hi: float | None = Field(
        default=None, ge=0, le=100, description="level loop output high limit, %"
    )

    @model_validator(mode="after")
    def _one_valve(self) -> Perturbation:
        if self.valve_pct is not None and self.valve_factor is not None:
            raise ValueError("valve_pct and valve_factor: give one of them")
        return self


class Supervisor(BaseModel):
    """When to fall back to the safe gains, and what 'settled' means afterwards.

    The limits are in cm; each left out is a fraction of the level transmitter's span, taken
    from the register map when the run starts (:meth:`for_span`): on the paper's 0-100 cm rig
    the paper's 1, 5, 95 and 0.25 cm, on a 200 cm tank twice those."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(default=True, description="supervise episodes at all")
    band_cm: float | None = Field(
        default=None, gt=0, description="|e| allowed at the end of an episode, cm (1 % of span)"
    )
    level_lo_cm: float | None = Field(
        default=None, ge=0, description="fall back at once below this level, cm (5 % of span)"
    )
    level_hi_cm: float | None = Field(
        default=None, gt=0, description="fall back at once above this level, cm (95 % of span)"
    )
    settle_band_cm: float | None = Field(
        default=None, gt=0, description="|e| that counts as settled, cm (0.25 % of span)"
    )
    settle_hold_s: float = Field(
        default=30.0, ge=0, description="plant s within the band to be settled"
    )
    settle_timeout_s: float = Field(
        default=900.0, gt=0, description="longest settling wait, plant s"
    )

    def for_span(self, span: tuple[float, float]) -> Supervisor:
        """Every limit in cm: those left out as their fraction of ``span`` (lo, hi)."""
        lo, hi = span
        width = hi - lo
        given = {
            "band_cm": (self.band_cm, 0.01 * width),
            "level_lo_cm": (self.level_lo_cm, lo + 0.05 * width),
            "level_hi_cm": (self.level_hi_cm, lo + 0.95 * width),
            "settle_band_cm": (self.settle_band_cm, 0.0025 * width),
        }
        return self.model_copy(update={k: v if v is not None else d for k, (v, d) in given.items()})


class Relay(BaseModel):
    """An Accutune-style relay test (a phase kind): loop 1 in manual at the output it had, then
    switched between u0 + d and u0 - d as the level crosses the phase's setpoint (with
    ``hysteresis``), until a steady limit cycle of ``min_cycles`` cycles forms or ``max_s``
    plant seconds pass. The output and automatic are restored after it either way."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    d: float = Field(default=5.0, gt=0, le=50, description="relay amplitude, % of output")
    hysteresis: float = Field(default=0.1, ge=0, description="dead band around the setpoint, cm")
    max_s: float = Field(default=3600.0, gt=0, description="longest test, plant s")
    min_cycles: int = Field(default=4, ge=2, le=100, description="cycles to call it steady")


class Sine(BaseModel):
    """A sine on the level setpoint (a phase kind, loop 1 in automatic): ``amplitude`` PV units
    about the phase's one setpoint at ``w`` rad/s (a whole number of samples per period),
    ``settle_periods`` periods for the transient and ``periods`` more to measure. The PV kept
    within ``band`` of the setpoint and the output off its limits, else the test stops; the
    setpoint is restored after it either way (``loopmath.sine_test``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    w: float = Field(gt=0, description="frequency, rad/s")
    amplitude: float = Field(gt=0, description="the setpoint sine's amplitude, PV units")
    settle_periods: int = Field(default=2, ge=1, le=100, description="periods before measuring")
    periods: int = Field(default=4, ge=2, le=100, description="periods measured")
    band: float = Field(gt=0, description="largest |PV - setpoint| allowed, PV units")


class Phase(BaseModel):
    """A block of episodes under one set of conditions."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(default="phase", description="label in the events and the progress display")
    setpoints: list[float] = Field(
        default_factory=list, description="level setpoints, one episode each, cm"
    )
    output_steps: list[float] = Field(
        default_factory=list,
        description="open loop: loop 1 output offsets from its start, % (loop 1 in manual)",
    )
    hold_s: float = Field(default=240.0, gt=0, description="timer per episode, plant s")
    cycles: int = Field(default=1, ge=1, le=10_000, description="passes over the setpoints")
    training: bool = Field(default=True, description="episodes are training data for the agent")
    perturb: Perturbation = Field(
        default_factory=Perturbation, description="conditions for this phase"
    )
    settle_s: float = Field(
        default=0.0,
        ge=0,
        description="plant s under this phase's conditions, at the setpoint in force, before "
        "its first episode (a changed plant reaches its new steady state first)",
    )
    relay: Relay | None = Field(
        default=None, description="a relay test about the phase's one setpoint (episodes: 1)"
    )
    sine: Sine | None = Field(
        default=None, description="a setpoint sine about the phase's one setpoint (episodes: 1)"
    )
    retune: tuple[float, float, float] | None = Field(
        default=None,
        description="multiplies the level loop's kp, ki and kd as the phase starts, left in "
        "force after it (an operator's retune by hand)",
    )

    @model_validator(mode="after")
    def _one_kind(self) -> Phase:
        if bool(self.setpoints) == bool(self.output_steps):
            raise ValueError("a phase has either setpoints or output_steps")
        if self.relay is not None and (len(self.setpoints) != 1 or self.cycles != 1):
            raise ValueError("a relay phase has one setpoint and one cycle")
        if self.sine is not None and (len(self.setpoints) != 1 or self.cycles != 1
                                      or self.relay is not None):  # fmt: skip
            raise ValueError("a sine phase has one setpoint and one cycle, and no relay")
        if any(not sp >= 0 for sp in self.setpoints):  # the range is the map's: checked at start
            raise ValueError("setpoints must be >= 0 (PV units)")
        if self.retune is not None and not all(0 < f <= 10 for f in self.retune):
            raise ValueError("retune factors must be > 0 and <= 10")
        return self


class Experiment(BaseModel):
    """What ``hmi-client run`` runs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(default="experiment", description="label")
    initial_sp: float = Field(
        default=60.0,
        ge=0,
        description="setpoint to settle at first, PV units (the PLC checks it against its range)",
    )
    settle_s: float = Field(
        default=120.0, ge=0, description="plant s at the initial setpoint first"
    )
    phases: list[Phase] = Field(min_length=1, description="what to run, in order")
    supervisor: Supervisor = Field(default_factory=Supervisor, description="the safe-gain fallback")
    gains: Tuning | None = Field(
        default=None, description="level loop gains to start with (kp, ki, kd)"
    )
    safe_gains: Tuning | None = Field(
        default=None, description="safe gains to give the PLC (kp, ki, kd)"
    )
    wait_for_gains: bool = Field(
        default=False, description="after each training episode, wait for the agent's gains"
    )
    gains_timeout_s: float = Field(
        default=600.0, gt=0, description="longest wait for the agent, wall s"
    )
    lockstep: bool | None = Field(
        default=None, description="step the PLC sample by sample (None: when it can)"
    )
    release: bool = Field(
        default=True,
        description="in lockstep, let the plant run on freely after the run (False: it stays "
        "held where the run ended, so that a following run starts from exactly that state)",
    )


class ExperimentError(HmiError):
    """An experiment file that does not validate, or a run that cannot go on."""


def load_experiment(path: Path) -> Experiment:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ExperimentError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path} is not valid TOML: {exc}") from exc
    try:
        return Experiment.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "experiment"
        raise ExperimentError(f"{path.name}: {where}: {err['msg']}") from exc
