"""Gain/Reset/Rate (HC900 units) <-> kp/ki/kd (per-second units): the one place they convert.

The HC900 computes in percent of range: Gain is % output per % PV (PB = 100/Gain), Reset is in
repeats per minute and Rate in minutes. Tuners here work in kp (dimensionless), ki (1/s) and
kd (s), as the paper's PID law writes them:

    ki = gain * reset / 60        kd = gain * rate * 60

The paper's incremental law multiplies kd by a second difference divided by the sample time,
so the derivative action it realises is kd/dt times the slope; at the level loop's 1 s sample
time that is kd itself. The HC900 accepts Rate 0 or 0.1-10 min; the paper's kd = 0.01 kp is a
rate of 0.01 s, so the emulator accepts 0-10 min and the HMI warns for a real controller.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

HC900_MIN_RATE_MIN = 0.1  # a real HC900 treats a smaller nonzero Rate as invalid
HC900_RESET_RANGE = (0.02, 50.0)  # repeats/min: the Reset an HC900 (and the emulator) accepts


def ki_range(kp: float) -> tuple[float, float]:
    """The ki (1/s) an HC900 accepts with this kp: Reset within ``HC900_RESET_RANGE``, the low
    end raised by a float32 ulp's worth so that the Reset written rounds to no less than it."""
    lo, hi = HC900_RESET_RANGE
    return kp * lo * (1.0 + 1e-6) / 60.0, kp * hi * (1.0 - 1e-6) / 60.0


class PidGains(BaseModel):
    """PID gains in per-second units."""

    model_config = ConfigDict(frozen=True)

    kp: float = Field(gt=0, description="proportional gain, % output per % PV")
    ki: float = Field(ge=0, description="integral gain, 1/s")
    kd: float = Field(ge=0, description="derivative gain, s")


class HC900Tuning(BaseModel):
    """PID tuning in the HC900's units."""

    model_config = ConfigDict(frozen=True)

    gain: float = Field(gt=0, description="Gain, % output per % PV")
    reset: float = Field(ge=0, description="Reset, repeats/min")
    rate: float = Field(ge=0, description="Rate, min")


def to_hc900(gains: PidGains) -> HC900Tuning:
    """kp, ki [1/s], kd [s] -> Gain, Reset [repeats/min], Rate [min]."""
    return HC900Tuning(
        gain=gains.kp, reset=60.0 * gains.ki / gains.kp, rate=gains.kd / (60.0 * gains.kp)
    )


def from_hc900(tuning: HC900Tuning) -> PidGains:
    """Gain, Reset [repeats/min], Rate [min] -> kp, ki [1/s], kd [s]."""
    return PidGains(
        kp=tuning.gain, ki=tuning.gain * tuning.reset / 60.0, kd=tuning.gain * tuning.rate * 60.0
    )


def paper_start(kp: float) -> PidGains:
    """The paper's starting tuning for the level loop from ``kp``: ki = kp/60 (Reset 1 repeat
    per minute), kd = 0.01 kp (its RL runs start from kp = 4 and kp = 2)."""
    return PidGains(kp=kp, ki=kp / 60.0, kd=0.01 * kp)
