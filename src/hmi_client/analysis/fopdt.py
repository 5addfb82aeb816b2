"""First-order-plus-dead-time identification from step-test data (scipy.optimize).

    y(t) = y0 + K * du * (1 - exp(-(t - theta) / tau))   for t > theta, else y0

Several steps (up and down, each with its own start) are fitted to one model. The fit reports
its quality (rms residual, and R^2 over all samples) and refuses data that cannot support it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from hmi_client.data import Row

F64 = npt.NDArray[np.float64]


class FitError(ValueError):
    """The data cannot support a FOPDT fit (no step, too short, saturated)."""


@dataclass(frozen=True)
class StepData:
    """One open-loop step: samples from the moment the input moved by ``du``."""

    t: F64  # s, from the step
    y: F64  # output, e.g. cm
    du: float  # input step, e.g. % of the flow span
    y0: float  # output before the step


@dataclass(frozen=True)
class Fopdt:
    k: float  # output units per input unit
    tau: float  # s
    theta: float  # s
    rms: float  # residual, output units
    r2: float  # coefficient of determination over all samples

    def as_dict(self) -> dict[str, float]:
        return {"K": self.k, "tau": self.tau, "theta": self.theta, "rms": self.rms, "r2": self.r2}


def response(t: F64, k: float, tau: float, theta: float, du: float) -> F64:
    """Deviation from y0 of the model's step response."""
    return k * du * np.where(t > theta, 1.0 - np.exp(-(t - theta) / tau), 0.0)


def fit(
    steps: Sequence[StepData],
    *,
    min_duration_tau: float = 1.0,
    saturation: tuple[float, float] | None = None,
    u_start: Sequence[float] | None = None,
    max_error: float = 0.5,
) -> Fopdt:
    """Fit one FOPDT model to ``steps``.

    A fit whose rms error exceeds ``max_error`` times the largest response it models (|K du|)
    is refused: the record is too short or too noisy for a model (a 20 s step of a 300 s lag
    fits as noise).

    ``saturation`` (lo, hi) with ``u_start`` (the input before each step) rejects steps that
    push the input past its limits.
    """
    if not steps:
        raise FitError("no step data")
    for i, s in enumerate(steps):
        if abs(s.du) < 1e-9:
            raise FitError(f"step {i}: the input did not move")
        if len(s.t) < 10:
            raise FitError(f"step {i}: {len(s.t)} samples are too few")
        if saturation is not None and u_start is not None:
            lo, hi = saturation
            if not lo <= u_start[i] + s.du <= hi:
                raise FitError(
                    f"step {i}: the input {u_start[i] + s.du:g} is outside {lo:g}..{hi:g} (saturated)"
                )
    y_all = np.concatenate([s.y - s.y0 for s in steps])
    span = float(max(s.t[-1] for s in steps))
    moved = max(abs(float(np.max(np.abs(s.y - s.y0)))) for s in steps)
    if moved < 1e-6:
        raise FitError("the output did not respond: no step to fit")

    def residual(q: F64) -> F64:
        return np.concatenate([response(s.t, q[0], q[1], q[2], s.du) - (s.y - s.y0) for s in steps])

    k0 = float(np.mean([(s.y[-1] - s.y0) / s.du for s in steps]))
    x0 = [k0 if k0 != 0 else 1.0, span / 4, span / 50]
    sol = least_squares(
        residual, x0=x0, bounds=([-np.inf, 1e-6, 0.0], [np.inf, 100 * span, span / 2])
    )
    k, tau, theta = (float(v) for v in sol.x)
    if tau * min_duration_tau > span:
        raise FitError(
            f"the record ({span:g} s) is shorter than the fitted time constant ({tau:g} s): too short"
        )
    res = sol.fun
    rms = float(np.sqrt(np.mean(res**2)))
    ss = float(np.sum((y_all - y_all.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / ss if ss > 0 else float("nan")
    size = abs(k) * max(abs(s.du) for s in steps)
    if not rms <= max_error * size:
        raise FitError(
            f"the fitted model's rms error ({rms:.3g}) is over {max_error:g} times the response "
            f"it models ({size:.3g}): the record ({span:g} s) is too short or too noisy"
        )
    return Fopdt(k, tau, theta, rms, r2)


def steps_from_rows(rows: Sequence[Row]) -> list[StepData]:
    """Each output step of a recorded step test (episodes > 0), from the sample before it to
    the next step."""
    steps = []
    for ep in sorted({r.episode for r in rows if r.episode > 0}):
        idx = [i for i, r in enumerate(rows) if r.episode == ep]
        if idx[0] == 0 or len(idx) < 2:
            continue
        before = rows[idx[0] - 1]
        du = rows[idx[0]].out - before.out
        if abs(du) < 1e-9:
            continue
        rs = [rows[i] for i in idx]
        dt = rs[1].plant_time_s - rs[0].plant_time_s
        t = np.arange(1, len(rs) + 1, dtype=np.float64) * dt
        steps.append(StepData(t, np.asarray([r.pv for r in rs], dtype=np.float64), du, before.pv))
    return steps
