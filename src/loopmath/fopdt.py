"""First-order-plus-dead-time identification from step-test data (scipy.optimize).

    y(t) = y0 + K * du * (1 - exp(-(t - theta) / tau))   for t > theta, else y0

Several steps (up and down, each with its own start) are fitted to one model. The fit reports
its quality (rms residual, and R^2 over all samples) and refuses data that cannot support it.

:func:`fit_sopdt` fits the same steps with a second lag, K e^{-theta s} / ((tau s + 1)
(tau2 s + 1)). The FOPDT model is what SIMC and the paper's figures take. The second lag stands
for the rig's small lags (pump, pipes, level sensor, flow loop), which a pure delay does not: on
the soft-PLC the FOPDT fit puts the dead time at 10.4 s, and its frequency response keeps its
gain above 0.1 rad/s where the rig's rolls off, so it over-states Ms (2.10 against the rig's
1.47 for the best PID); the second-lag fit gives 1.58 (``bench.rig_ms``). A stability or
overshoot check near the optimum wants that one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from pydantic import Field
from scipy.optimize import least_squares

from loopmath.model import LoopModel, response, response2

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


class StepFit(LoopModel):
    """A model fitted to step tests (a :class:`~loopmath.model.LoopModel`, K in the PV's units
    per % of the input) and how well it explains them. ``second_lag``: fitted with a second
    lag (:func:`fit_sopdt`); else FOPDT, ``tau2 = 0``."""

    rms: float = Field(default=math.nan, description="residual, output units")
    r2: float = Field(default=math.nan, description="coefficient of determination, all samples")
    second_lag: bool = Field(default=False, description="fitted with a second lag")

    @property
    def model(self) -> LoopModel:
        """The model alone."""
        return LoopModel(**self.model_dump(include=set(LoopModel.model_fields)))

    def as_dict(self) -> dict[str, float]:
        """The step test's model file's form (``hmi_client.analysis.model_file``)."""
        lag = {"tau2": self.tau2} if self.second_lag else {}
        return {"K": self.k, "tau": self.tau, **lag, "theta": self.theta, "rms": self.rms,
                "r2": self.r2}  # fmt: skip


class StepModels(NamedTuple):
    """What a step test fits: the FOPDT model (SIMC's, the paper's) and the one with a second
    lag (the stability check's and the oracle's)."""

    fopdt: StepFit
    sopdt: StepFit


def fit(
    steps: Sequence[StepData],
    *,
    min_duration_tau: float = 1.0,
    saturation: tuple[float, float] | None = None,
    u_start: Sequence[float] | None = None,
    max_error: float = 0.5,
    pv_span: float = 100.0,
    units: str = "%",
) -> StepFit:
    """Fit one FOPDT model to ``steps``.

    A fit whose rms error exceeds ``max_error`` times the largest response it models (|K du|)
    is refused: the record is too short or too noisy for a model (a 20 s step of a 300 s lag
    fits as noise).

    ``saturation`` (lo, hi) with ``u_start`` (the input before each step) rejects steps that
    push the input past its limits. ``pv_span`` and ``units``: the PV's range and units, in
    which K is (the model's :attr:`~loopmath.model.LoopModel.k_pct` is then the PID's K).
    """
    span = _check(steps, saturation, u_start)

    def residual(q: F64) -> F64:
        return np.concatenate([response(s.t, q[0], q[1], q[2], s.du) - (s.y - s.y0) for s in steps])

    k0 = float(np.mean([(s.y[-1] - s.y0) / s.du for s in steps]))
    x0 = [k0 if k0 != 0 else 1.0, span / 4, span / 50]
    sol = least_squares(
        residual, x0=x0, bounds=([-np.inf, 1e-6, 0.0], [np.inf, 100 * span, span / 2])
    )
    k, tau, theta = (float(v) for v in sol.x)
    rms, r2 = _quality(steps, sol.fun, k, tau, span, min_duration_tau, max_error)
    return StepFit(k=k, tau=tau, theta=theta, rms=rms, r2=r2, pv_span=pv_span, units=units)


def fit_sopdt(
    steps: Sequence[StepData],
    *,
    min_duration_tau: float = 1.0,
    saturation: tuple[float, float] | None = None,
    u_start: Sequence[float] | None = None,
    max_error: float = 0.5,
    start: StepFit | None = None,
) -> StepFit:
    """Fit one second-lag model to ``steps``, from their FOPDT fit (``start``, if the caller
    has it already; its dead time shared between the delay and the second lag to start); the
    same checks as :func:`fit`."""
    span = _check(steps, saturation, u_start)
    first = start if start is not None else fit(
        steps, min_duration_tau=min_duration_tau, saturation=saturation, u_start=u_start,
        max_error=max_error,
    )  # fmt: skip

    def residual(q: F64) -> F64:
        return np.concatenate(
            [response2(s.t, q[0], q[1], q[2], q[3], s.du) - (s.y - s.y0) for s in steps]
        )

    half = max(first.theta / 2, 1e-3)
    x0 = [first.k, first.tau, half, half]
    sol = least_squares(
        residual, x0=x0,
        bounds=([-np.inf, 1e-6, 0.0, 0.0], [np.inf, 100 * span, span / 2, span / 2]),
    )  # fmt: skip
    k, tau, tau2, theta = (float(v) for v in sol.x)
    tau, tau2 = max(tau, tau2), min(tau, tau2)  # the same model either way round
    rms, r2 = _quality(steps, sol.fun, k, tau, span, min_duration_tau, max_error)
    return StepFit(k=k, tau=tau, tau2=tau2, theta=theta, rms=rms, r2=r2, second_lag=True,
                   pv_span=first.pv_span, units=first.units)  # fmt: skip


def _check(
    steps: Sequence[StepData],
    saturation: tuple[float, float] | None,
    u_start: Sequence[float] | None,
) -> float:
    """Refuse steps that cannot support a fit; the longest step's duration, s."""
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
    moved = max(abs(float(np.max(np.abs(s.y - s.y0)))) for s in steps)
    if moved < 1e-6:
        raise FitError("the output did not respond: no step to fit")
    return float(max(s.t[-1] for s in steps))


def _quality(
    steps: Sequence[StepData],
    res: F64,
    k: float,
    tau: float,
    span: float,
    min_duration_tau: float,
    max_error: float,
) -> tuple[float, float]:
    """(rms, R^2) of a fit, or FitError if the record cannot support it."""
    if tau * min_duration_tau > span:
        raise FitError(
            f"the record ({span:g} s) is shorter than the fitted time constant ({tau:g} s): too short"
        )
    y_all = np.concatenate([s.y - s.y0 for s in steps])
    rms = float(np.sqrt(np.mean(res**2)))
    ss = float(np.sum((y_all - y_all.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / ss if ss > 0 else float("nan")
    size = abs(k) * max(abs(s.du) for s in steps)
    if not rms <= max_error * size:
        raise FitError(
            f"the fitted model's rms error ({rms:.3g}) is over {max_error:g} times the response "
            f"it models ({size:.3g}): the record ({span:g} s) is too short or too noisy"
        )
    return rms, r2
