"""The paper's two-tank plant: pump, inflow, outflow, level and measured level.

Units: level in cm, flows in L/min, pump speed and valve opening in %, time in s.

    tau_p   dp/dt     + p     = p_cmd                                   pump speed
    tau_in  df_in/dt  + f_in  = f_max * p / 100                        inflow
    tau_out df_out/dt + f_out = v/100 * pi r_pipe^2 f_c sqrt(2 g l)     outflow (Bernoulli)
    pi r_tank^2 dl/dt         = f_in - f_out                           level
    tau_m   dm/dt     + m     = l                                      measured level

The valve opening ``v`` scales the outflow (100 % is the calibrated plant). The tank is
physical: the level stays within 0 .. height (the excess spills over, an empty tank drains
nothing).
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import NamedTuple

from pydantic import BaseModel, ConfigDict, Field

G_CM_S2 = 981.0
_LPM_TO_CM3_S = 1000.0 / 60.0


class PlantParams(BaseModel):
    """Physical constants of the rig. Defaults are calibrated to the paper's FOPDT model
    (K = 3.44 cm per % of flow span, tau = 301.19 s, theta = 9.21 s around 60 cm); see
    tests/plc_emulator/test_calibration.py."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    r_tank_cm: float = Field(default=11.85, gt=0, description="top tank radius, cm")
    height_cm: float = Field(default=100.0, gt=0, description="top tank height, cm")
    r_pipe_cm: float = Field(default=0.52, gt=0, description="outlet pipe radius, cm")
    discharge_coeff: float = Field(
        default=0.6, gt=0, le=1, description="outlet discharge coefficient f_c"
    )
    f_max_lpm: float = Field(default=60.0, gt=0, description="pump flow at 100 % speed, L/min")
    tau_p_s: float = Field(default=1.0, ge=0, description="pump time constant, s")
    tau_in_s: float = Field(default=1.5, ge=0, description="inflow time constant, s")
    tau_out_s: float = Field(default=1.5, ge=0, description="outflow time constant, s")
    tau_m_s: float = Field(default=2.0, ge=0, description="level measurement time constant, s")

    @cached_property
    def coeffs(self) -> _Coeffs:
        """Constants the derivatives use, folded once."""
        area = math.pi * self.r_tank_cm**2
        k_out = math.pi * self.r_pipe_cm**2 * self.discharge_coeff * math.sqrt(2.0 * G_CM_S2)
        return _Coeffs(
            level_per_lpm=_LPM_TO_CM3_S / area,
            out_lpm_per_sqrt_cm=k_out / _LPM_TO_CM3_S,
            f_max=self.f_max_lpm,
            inv_tau_p=_inv(self.tau_p_s),
            inv_tau_in=_inv(self.tau_in_s),
            inv_tau_out=_inv(self.tau_out_s),
            inv_tau_m=_inv(self.tau_m_s),
            height=self.height_cm,
        )

    def steady_state(self, level_cm: float, valve_pct: float = 100.0) -> PlantState:
        """The plant at rest at ``level_cm``: inflow equals outflow, the pump holds it."""
        c = self.coeffs
        flow = valve_pct / 100.0 * c.out_lpm_per_sqrt_cm * math.sqrt(max(level_cm, 0.0))
        pump = 100.0 * flow / c.f_max
        return PlantState(pump, flow, flow, level_cm, level_cm)


def _inv(tau: float) -> float:
    # A zero time constant is not a filter; a tiny one keeps the ODE form (and RK4 stable at
    # the scan steps used here only when tau >> dt, which PlantParams' users must respect).
    return 1.0 / max(tau, 1e-3)


class _Coeffs(NamedTuple):
    level_per_lpm: float  # cm/s per L/min of net inflow
    out_lpm_per_sqrt_cm: float  # L/min per sqrt(cm) of level, valve fully open
    f_max: float
    inv_tau_p: float
    inv_tau_in: float
    inv_tau_out: float
    inv_tau_m: float
    height: float


class PlantState(NamedTuple):
    """The five states, in the order of the equations."""

    pump_pct: float
    inflow_lpm: float
    outflow_lpm: float
    level_cm: float
    meas_cm: float


class PlantInputs(NamedTuple):
    """What acts on the plant during one step (held constant over it)."""

    pump_cmd_pct: float
    valve_pct: float = 100.0


def derivatives(
    x: PlantState | tuple[float, ...], u: PlantInputs, c: _Coeffs
) -> tuple[float, float, float, float, float]:
    """dx/dt of the five equations (per second)."""
    p, f_in, f_out, level, meas = x
    bern = u.valve_pct * 0.01 * c.out_lpm_per_sqrt_cm * math.sqrt(level if level > 0.0 else 0.0)
    return (
        (u.pump_cmd_pct - p) * c.inv_tau_p,
        (c.f_max * p * 0.01 - f_in) * c.inv_tau_in,
        (bern - f_out) * c.inv_tau_out,
        (f_in - f_out) * c.level_per_lpm,
        (level - meas) * c.inv_tau_m,
    )


def step(state: PlantState, inputs: PlantInputs, dt: float, params: PlantParams) -> PlantState:
    """Advance the plant by ``dt`` seconds with the inputs held (classical RK4), then apply the
    tank's physical limits."""
    c = params.coeffs
    x0 = state
    k1 = derivatives(x0, inputs, c)
    h = 0.5 * dt
    k2 = derivatives(tuple(x + h * k for x, k in zip(x0, k1, strict=True)), inputs, c)
    k3 = derivatives(tuple(x + h * k for x, k in zip(x0, k2, strict=True)), inputs, c)
    k4 = derivatives(tuple(x + dt * k for x, k in zip(x0, k3, strict=True)), inputs, c)
    s = dt / 6.0
    p, f_in, f_out, level, meas = (
        x + s * (a + 2.0 * b + 2.0 * cc + d)
        for x, a, b, cc, d in zip(x0, k1, k2, k3, k4, strict=True)
    )
    if level < 0.0:
        level = 0.0
    elif level > c.height:
        level = c.height
    return PlantState(p, f_in, f_out, level, meas)
