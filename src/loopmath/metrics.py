"""The paper's performance metrics (eq. metrics), per step change and averaged.

For one step change, with the error normalised by the step size (``e = (sp - y) / |step|``):

    IAE  = sum |e| dt                 ISE = sum e^2 dt
    TV   = sum |y_{t+1} - y_t| / |step|
    TV_u = sum |u_{t+1} - u_t| / |du_0|      du_0: the first move of u after the step
    %OS  = 100 * max |e(t)| over t where e(0) e(t) < 0   (0 if the PV never crosses the SP)
    ST   = first t after which |e| <= band for good (band: 5 % of the step by default)

Inputs are 1-D arrays sampled every ``dt`` seconds, starting at the step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

Array = npt.ArrayLike


@dataclass(frozen=True)
class StepMetrics:
    iae: float
    ise: float
    tv: float
    tv_u: float
    os_pct: float
    st_s: float  # NaN if it never settles within the record
    step: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class MetricsError(ValueError):
    """The data cannot give the metric (no step, too short)."""


def step_metrics(y: Array, sp: Array, u: Array, dt: float, *, band: float = 0.05) -> StepMetrics:
    """Metrics of one step response (see the module docstring)."""
    y_, sp_, u_ = (np.asarray(a, dtype=float) for a in (y, sp, u))
    if not (len(y_) == len(sp_) == len(u_)) or len(y_) < 3:
        raise MetricsError("y, sp and u must have the same length, at least 3 samples")
    step = float(sp_[0] - y_[0])
    if abs(step) < 1e-9:
        raise MetricsError("no step: the error is zero at the start")
    e = (sp_ - y_) / abs(step)
    du = np.diff(u_)
    moves = np.flatnonzero(np.abs(du) > 1e-12)
    du0 = abs(du[moves[0]]) if len(moves) else 0.0
    crossed = e * np.sign(e[0]) < 0
    outside = np.flatnonzero(np.abs(e) > band)
    if len(outside) == 0:
        st = 0.0
    elif outside[-1] == len(e) - 1:
        st = float("nan")
    else:
        st = float((outside[-1] + 1) * dt)
    return StepMetrics(
        iae=float(np.sum(np.abs(e)) * dt),
        ise=float(np.sum(e**2) * dt),
        tv=float(np.sum(np.abs(np.diff(y_))) / abs(step)),
        tv_u=float(np.sum(np.abs(du)) / du0) if du0 > 0 else float("nan"),
        os_pct=float(100.0 * np.max(np.abs(e[crossed]))) if crossed.any() else 0.0,
        st_s=st,
        step=step,
    )


def average(metrics: Sequence[StepMetrics]) -> dict[str, float]:
    """The mean of each metric over step changes, ignoring NaN (never settled, no input move)."""
    if not metrics:
        raise MetricsError("no step changes")
    out = {}
    for k in ("iae", "ise", "tv", "tv_u", "os_pct", "st_s"):
        vals = np.array([getattr(m, k) for m in metrics], dtype=float)
        out[k] = float(np.mean(vals[~np.isnan(vals)])) if (~np.isnan(vals)).any() else float("nan")
    return out
