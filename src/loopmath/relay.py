"""Relay autotuning in the spirit of Honeywell's Accutune III: read the limit cycle, apply a rule.

A relay of amplitude ``d`` (with hysteresis) on the loop output makes the PV oscillate with
amplitude ``a`` and period ``Pu``; the describing function gives the ultimate gain
Ku = 4 d / (pi a). Two rules follow:

- ``fast``: Ziegler-Nichols (aimed at quarter-amplitude damping), PID: Kc = 0.6 Ku, Ti = Pu/2,
  Td = Pu/8;
- ``slow``: a damped PI, as Accutune III's slow mode is meant to be: Kc = Ku/4, Ti = 4 Pu.
  Tyreus-Luyben's PI (Kc = Ku/3.2, Ti = 2.2 Pu) assumes the cycle is set by dead time and a
  comparable lag; on a lag-dominant loop such as this level (tau ~ 30 theta, Pu ~ 4 theta) its
  integral is fast against the lag and a setpoint step overshoots by 14 %. With the integral
  time at 4 Pu (~16 theta) and the gain a little lower the step overshoots by about 3 %
  (measured on the soft-PLC: tests/loopmath/test_relay.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from hc900 import Tuning

Mode = Literal["fast", "slow"]


class RelayError(ValueError):
    """No usable limit cycle (too few cycles, not yet steady)."""


@dataclass(frozen=True)
class LimitCycle:
    amplitude: float  # PV half peak-to-peak
    period_s: float
    relay_d: float
    cycles: int

    @property
    def ku(self) -> float:
        return 4.0 * self.relay_d / (np.pi * self.amplitude)


def limit_cycle(
    t: npt.ArrayLike,
    e: npt.ArrayLike,
    *,
    relay_d: float,
    min_cycles: int = 3,
    tolerance: float = 0.15,
) -> LimitCycle:
    """The limit cycle in the error signal ``e = sp - pv`` (use the last ``min_cycles`` cycles)."""
    t_, e_ = np.asarray(t, dtype=float), np.asarray(e, dtype=float)
    ups = np.flatnonzero((e_[:-1] < 0) & (e_[1:] >= 0))  # upward zero crossings of e
    if len(ups) < min_cycles + 1:
        raise RelayError(
            f"only {max(0, len(ups) - 1)} full cycles; at least {min_cycles} are needed"
        )
    # interpolated crossing times
    tc = t_[ups] + (t_[ups + 1] - t_[ups]) * (-e_[ups]) / (e_[ups + 1] - e_[ups])
    periods = np.diff(tc)[-min_cycles:]
    amps = [
        0.5 * (e_[a:b].max() - e_[a:b].min())
        for a, b in zip(ups[-min_cycles - 1 : -1], ups[-min_cycles:], strict=True)
    ]
    if np.ptp(periods) > tolerance * periods.mean() or np.ptp(amps) > tolerance * np.mean(amps):
        raise RelayError("the oscillation has not settled into a limit cycle yet")
    return LimitCycle(float(np.mean(amps)), float(periods.mean()), relay_d, len(ups) - 1)


def relay_tuning(cycle: LimitCycle, mode: Mode) -> Tuning:
    ku, pu = cycle.ku, cycle.period_s
    if mode == "fast":
        kc, ti, td = 0.6 * ku, pu / 2.0, pu / 8.0
        return Tuning(kp=kc, ki=kc / ti, kd=kc * td)
    if mode == "slow":
        kc, ti = ku / 4.0, 4.0 * pu
        return Tuning(kp=kc, ki=kc / ti, kd=0.0)
    raise ValueError(f"mode must be fast or slow, not {mode!r}")
