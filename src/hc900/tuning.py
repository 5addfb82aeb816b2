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

from hc900.pid_law import LoopGains

HC900_MIN_RATE_MIN = 0.1  # a real HC900 treats a smaller nonzero Rate as invalid
HC900_RESET_RANGE = (0.02, 50.0)  # repeats/min: the Reset an HC900 (and the emulator) accepts


def ki_range(kp: float) -> tuple[float, float]:
    """The ki (1/s) an HC900 accepts with this kp: Reset within ``HC900_RESET_RANGE``, the low
    end raised by a float32 ulp's worth so that the Reset written rounds to no less than it."""
    lo, hi = HC900_RESET_RANGE
    return kp * lo * (1.0 + 1e-6) / 60.0, kp * hi * (1.0 - 1e-6) / 60.0


KTAU = 0.1  # the law's anti-windup gain, 1/s: the soft-PLC's default for both loops
TF = 0.1  # the law's derivative filter coefficient: the soft-PLC's default


class HC900Tuning(BaseModel):
    """PID tuning in the HC900's units."""

    model_config = ConfigDict(frozen=True)

    gain: float = Field(gt=0, description="Gain, % output per % PV")
    reset: float = Field(ge=0, description="Reset, repeats/min")
    rate: float = Field(ge=0, description="Rate, min")


class Tuning(BaseModel):
    """One loop's tuning: what every tuner proposes, every check judges and the HMI writes.

    kp, ki and kd are in per-second units (``ki = Gain * Reset / 60``, ``kd = Gain * Rate *
    60``); ktau and tf are the paper's law's anti-windup gain and derivative filter. An HC900
    holds the first three as Gain/Reset/Rate (:meth:`to_hc900`); the soft-PLC also holds ktau
    and tf (tags ``loopN.ktau`` and ``loopN.tf`` of its lab block)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kp: float = Field(gt=0, description="proportional gain, % output per % PV")
    ki: float = Field(ge=0, description="integral gain, 1/s")
    kd: float = Field(ge=0, description="derivative gain, s")
    ktau: float = Field(default=KTAU, ge=0, le=1, description="anti-windup gain ktau, 1/s")
    tf: float = Field(default=TF, ge=0, le=1, description="derivative filter coefficient Tf")

    @property
    def pid(self) -> tuple[float, float, float]:
        """(kp, ki, kd)."""
        return self.kp, self.ki, self.kd

    def pid_dict(self) -> dict[str, float]:
        """{"kp", "ki", "kd"}: a record's columns where ktau and tf are not the tuner's."""
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}

    def replace(self, **changes: float) -> Tuning:
        """A copy with ``changes``, validated as a new tuning is."""
        return Tuning(**{**self.model_dump(), **changes})

    def scaled(self, f: tuple[float, float, float]) -> Tuning:
        """kp, ki and kd each times its factor; ktau and tf kept."""
        return self.replace(kp=self.kp * f[0], ki=self.ki * f[1], kd=self.kd * f[2])

    def to_hc900(self) -> HC900Tuning:
        """kp, ki [1/s], kd [s] -> Gain, Reset [repeats/min], Rate [min]."""
        return HC900Tuning(
            gain=self.kp, reset=60.0 * self.ki / self.kp, rate=self.kd / (60.0 * self.kp)
        )

    @classmethod
    def from_hc900(cls, hc: HC900Tuning, *, ktau: float = KTAU, tf: float = TF) -> Tuning:
        """Gain, Reset [repeats/min], Rate [min] -> kp, ki [1/s], kd [s], with this ktau/tf."""
        return cls(
            kp=hc.gain, ki=hc.gain * hc.reset / 60.0, kd=hc.gain * hc.rate * 60.0, ktau=ktau, tf=tf
        )

    def law(self) -> LoopGains:
        """The law's own form (``hc900.pid_law``), which also carries arrays of gains."""
        return LoopGains(kp=self.kp, ki=self.ki, kd=self.kd, ktau=self.ktau, tf=self.tf)


def paper_start(kp: float) -> Tuning:
    """The paper's starting tuning for the level loop from ``kp``: ki = kp/60 (Reset 1 repeat
    per minute), kd = 0.01 kp (its RL runs start from kp = 4 and kp = 2)."""
    return Tuning(kp=kp, ki=kp / 60.0, kd=0.01 * kp)
