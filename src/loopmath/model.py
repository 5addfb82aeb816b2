"""One loop's model: K e^{-theta s} / ((tau s + 1)(tau2 s + 1)), from the controller's output.

Every part of the lab that holds a model holds this one: the step test's fits
(:mod:`loopmath.fopdt`, in PV units such as cm), identification from the historian
(:mod:`loopmath.identify`, in % of the PV span), the agent's stability check
(``AgentConfig.model``), the study's results and the offline proposal. ``tau2 = 0`` is the
FOPDT model. K is in PV units per % of output, with ``pv_span`` the PV range the PID's 100 %
stands for, so that the PID's own units (% of span per %) are :attr:`LoopModel.k_pct` whatever
the PV's units are.
"""

from __future__ import annotations

from typing import TypedDict

import numpy as np
import numpy.typing as npt
from pydantic import AliasChoices, BaseModel, ConfigDict, Field

F64 = npt.NDArray[np.float64]
C128 = npt.NDArray[np.complex128]


def response(t: F64, k: float, tau: float, theta: float, du: float) -> F64:
    """Deviation from rest of the FOPDT model's step response (the fitter's form)."""
    out: F64 = k * du * np.where(t > theta, 1.0 - np.exp(-(t - theta) / tau), 0.0)
    return out


def response2(t: F64, k: float, tau: float, tau2: float, theta: float, du: float) -> F64:
    """Deviation from rest of the second-lag model's step response (the fitter's form)."""
    x = np.maximum(t - theta, 0.0)
    if tau2 <= 1e-9 * tau:
        shape = 1.0 - np.exp(-x / tau)
    elif abs(tau - tau2) <= 1e-6 * tau:  # a double lag
        shape = 1.0 - (1.0 + x / tau) * np.exp(-x / tau)
    else:
        shape = 1.0 - (tau * np.exp(-x / tau) - tau2 * np.exp(-x / tau2)) / (tau - tau2)
    out: F64 = k * du * np.where(t > theta, shape, 0.0)
    return out


class PlantArgs(TypedDict):
    """A model as the loop functions take it, K in the PID's units."""

    k: float
    tau: float
    theta: float
    tau2: float


class LoopModel(BaseModel):
    """K e^{-theta s} / ((tau s + 1)(tau2 s + 1)), K in ``units`` per % of output."""

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    k: float = Field(
        validation_alias=AliasChoices("k", "K"),
        serialization_alias="K",  # as the step test's model file and the study's results say it
        description="process gain K, PV units per % output (% PV per % output when units is %)",
    )
    tau: float = Field(
        gt=0, validation_alias=AliasChoices("tau", "tau_s"), description="time constant tau, s"
    )
    theta: float = Field(
        ge=0, validation_alias=AliasChoices("theta", "theta_s"), description="dead time theta, s"
    )
    tau2: float = Field(
        default=0.0,
        ge=0,
        validation_alias=AliasChoices("tau2", "tau2_s"),
        description="second lag, s (0: the FOPDT model K e^-theta s / (tau s + 1))",
    )
    pv_span: float = Field(
        default=100.0, gt=0, description="PV range of the PID's 100 %, in units (100 for %)"
    )
    units: str = Field(default="%", min_length=1, description="the PV's units")

    @property
    def k_pct(self) -> float:
        """K in the PID's units: % of the PV span per % of output."""
        return self.k * 100.0 / self.pv_span

    def in_pct(self) -> LoopModel:
        """The same model with K in % of the PV span per % of output (the PID's units)."""
        if self.units == "%" and self.pv_span == 100.0:
            return self
        return self.model_copy(update={"k": self.k_pct, "pv_span": 100.0, "units": "%"})

    def step(self, t: F64, du: float = 1.0) -> F64:
        """Deviation of the PV from rest (in ``units``), ``t`` s after the output stepped by
        ``du`` %."""
        return response2(np.asarray(t, dtype=np.float64), self.k, self.tau, self.tau2,
                         self.theta, du)  # fmt: skip

    def frequency(self, w: F64) -> C128:
        """G(jw) at ``w`` rad/s, in the PID's units (% of span per %)."""
        s = 1j * np.asarray(w, dtype=np.float64)
        g = self.k_pct * np.exp(-s * self.theta) / ((self.tau * s + 1.0) * (self.tau2 * s + 1.0))
        return np.asarray(g, dtype=np.complex128)

    def plant_kwargs(self) -> PlantArgs:
        """``k, tau, theta, tau2`` in the PID's units, as the loop functions of
        :mod:`loopmath.sensitivity` and :mod:`loopmath.closed_loop` take them."""
        return PlantArgs(k=self.k_pct, tau=self.tau, theta=self.theta, tau2=self.tau2)


__all__ = ["LoopModel", "PlantArgs", "response", "response2"]
