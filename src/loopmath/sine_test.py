"""Ms measured on the live loop: a small sine on the setpoint, one frequency after another.

The paper's incremental PID takes the setpoint through its P and I terms only and the
measurement through all three (derivative on the filtered PV), so in the loop's own units
(% of the PV span, % of the output)

    u = F r - C_y y,   F = [kp (1 - q) + ki T] / (1 - q),   q = exp(-jwT)

with C_y as in :mod:`loopmath.sensitivity`. A sine on the setpoint at w excites the closed loop;
at w the sampled process the loop sees is P = Y / U (both recorded each sample: the noise,
uncorrelated with the sine, averages out over whole periods), and the loop's sensitivity is
S = 1 / (1 + C_y P) with the controller the PLC runs. Nothing here assumes a model. Each
frequency is snapped to a whole number of samples per period; the estimate's spread over its
periods (one block each) gives its standard error, and Ms is the largest |S| measured, with
that point's error (the peak may lie between two frequencies: the grid's spacing bounds how
far, and the report says which frequency it was).

The setpoint's amplitude is sized so that the output's is about the user's (``amp_out`` % of
the output): |U / R| = |F S|, and |S| is near 1 around the crossover, so R = amp_out / |F|.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from loopmath.sensitivity import controller_response

F64 = npt.NDArray[np.float64]


def setpoint_response(w: float, *, kp: float, ki: float, dt: float) -> complex:
    """F(e^{jwT}): what multiplies the setpoint (P and I terms; no derivative on it)."""
    q = complex(np.exp(-1j * w * dt))
    return (kp * (1 - q) + ki * dt) / (1 - q)


def snapped(w: float, dt: float) -> tuple[float, int]:
    """``w`` moved to the nearest frequency with a whole number of samples per period (at
    least 4), and that number."""
    if not w > 0:
        raise ValueError(f"a frequency must be > 0 rad/s, not {w:g}")
    n = max(4, round(2 * math.pi / (w * dt)))
    return 2 * math.pi / (n * dt), n


def frequencies(w_peak: float, n: int, dt: float, *, lo: float = 0.3, hi: float = 2.5) -> list[float]:
    """``n`` frequencies log-spaced from ``lo`` to ``hi`` times ``w_peak`` (where a model puts
    the loop's peak of |S|), each snapped to whole samples, without repeats, below Nyquist."""
    if n < 2:
        raise ValueError(f"a sensitivity test needs at least 2 frequencies, not {n}")
    out: list[float] = []
    for w in np.logspace(math.log10(lo * w_peak), math.log10(hi * w_peak), n):
        ws, _ = snapped(float(min(w, 0.5 * math.pi / dt)), dt)
        if not out or abs(ws - out[-1]) > 1e-12:
            out.append(ws)
    return out


def _phasor(x: F64, w: float, dt: float) -> complex:
    """The amplitude phasor of ``x`` at ``w`` over its samples (whole periods)."""
    t = np.arange(len(x)) * dt
    return complex(2.0 * np.sum((x - x.mean()) * np.exp(-1j * w * t)) / len(x))


@dataclass(frozen=True)
class SinePoint:
    """One frequency's measurement."""

    w: float  # rad/s
    s: complex  # S(e^{jwT}) from all its periods
    s_abs_se: float  # standard error of |S| over its periods
    p: complex  # the sampled process, % PV per % output
    out_amp: float  # the output's amplitude, %
    pv_amp: float  # the PV's amplitude, % of span
    periods: int

    def as_dict(self) -> dict[str, float]:
        return {"w": self.w, "s_abs": abs(self.s), "s_abs_se": self.s_abs_se,
                "s_phase_deg": math.degrees(math.atan2(self.s.imag, self.s.real)),
                "p_abs": abs(self.p), "p_phase_deg": math.degrees(math.atan2(self.p.imag, self.p.real)),
                "out_amp": self.out_amp, "pv_amp": self.pv_amp, "periods": self.periods}  # fmt: skip


def sine_point(
    y_pct: Sequence[float],
    u_pct: Sequence[float],
    *,
    w: float,
    dt: float,
    per_period: int,
    kp: float,
    ki: float,
    kd: float,
    tf: float,
) -> SinePoint:
    """|S| at ``w`` from the PV (% of span) and output (%) of whole periods of the sine
    (``per_period`` samples each), the transient left out before them."""
    y, u = np.asarray(y_pct, dtype=np.float64), np.asarray(u_pct, dtype=np.float64)
    periods = len(y) // per_period
    if periods < 2 or len(u) != len(y):
        raise ValueError(f"need at least 2 whole periods of PV and output; got {len(y)} and "
                         f"{len(u)} samples of {per_period} per period")  # fmt: skip
    y, u = y[: periods * per_period], u[: periods * per_period]
    c = complex(controller_response(np.array([w]), kp=kp, ki=ki, kd=kd, tf=tf, dt=dt)[0])

    def s_of(yb: F64, ub: F64) -> tuple[complex, complex]:
        uw = _phasor(ub, w, dt)
        if abs(uw) == 0.0:
            raise ValueError(f"the output did not move at {w:g} rad/s")
        p = _phasor(yb, w, dt) / uw
        return 1.0 / (1.0 + c * p), p

    blocks = [abs(s_of(y[i : i + per_period], u[i : i + per_period])[0])
              for i in range(0, len(y), per_period)]  # fmt: skip
    s, p = s_of(y, u)
    se = float(np.std(blocks, ddof=1) / math.sqrt(len(blocks)))
    return SinePoint(w, s, se, p, abs(_phasor(u, w, dt)), abs(_phasor(y, w, dt)), periods)


def peak(points: Sequence[SinePoint]) -> SinePoint:
    """The point with the largest |S|: Ms as measured (its ``s_abs_se`` its error)."""
    if not points:
        raise ValueError("no frequencies measured")
    return max(points, key=lambda pt: abs(pt.s))


def setpoint_amplitude(amp_out: float, w: float, *, kp: float, ki: float, dt: float) -> float:
    """The setpoint sine's amplitude (% of the PV span) for an output sine of about ``amp_out``
    % (|S| taken as 1)."""
    return amp_out / abs(setpoint_response(w, kp=kp, ki=ki, dt=dt))
