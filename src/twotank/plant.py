"""The paper's two-tank plant: pump, inflow, outflow, level and measured level.

Units: level in cm, flows in L/min, pump speed and valve opening in %, time in s.

    tau_p   dp/dt     + p     = p_cmd                                   pump speed
    tau_in  df_in/dt  + f_in  = f_max * p / 100                        inflow
    tau_out df_out/dt + f_out = v/100 * pi r_pipe^2 f_c sqrt(2 g l)     outflow (Bernoulli)
    pi r_tank^2 dl/dt         = f_in - f_out                           level
    tau_m   dm/dt     + m     = l                                      measured level

The valve opening ``v`` scales the outflow (100 % is the calibrated plant). The tank is
physical: the level stays within 0 .. height (the excess spills over, an empty tank drains
nothing). A long sample line delays what the transmitter reads by ``dead_time_s``; that delay
is the rig's (``twotank.cascade``), after the measurement lag, so the ODE here has none.

``derivatives`` and ``step`` take floats (the soft-PLC: one tank) or numpy arrays of one shape
(``twotank.batch``: a tank a column, the coefficients arrays of the same shape), with the same
code: only ``*``, ``+``, ``_sqrt_pos`` and ``_coeffs`` below and the PID law's ``limit``, which
dispatch on the type.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hc900.pid_law import limit

G_CM_S2 = 981.0
_LPM_TO_CM3_S = 1000.0 / 60.0


class PlantParams(BaseModel):
    """Physical constants of the rig. Defaults are calibrated to the paper's FOPDT model
    (K = 3.44 cm per % of flow span, tau = 301.19 s, theta = 9.21 s around 60 cm); see
    tests/plc_emulator/test_calibration.py."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # The bounds are physical (what a bench-top two-tank rig can be), wider than the family's
    # ranges (twotank.family): a value outside them is refused, naming the field.
    r_tank_cm: float = Field(default=11.85, ge=2, le=100, description="top tank radius, cm")
    height_cm: float = Field(default=100.0, ge=10, le=1000, description="top tank height, cm")
    r_pipe_cm: float = Field(default=0.52, ge=0.05, le=5, description="outlet pipe radius, cm")
    discharge_coeff: float = Field(
        default=0.6, gt=0, le=1, description="outlet discharge coefficient f_c"
    )
    f_max_lpm: float = Field(
        default=60.0, ge=1, le=1000, description="pump flow at 100 % speed, L/min"
    )
    tau_p_s: float = Field(default=1.0, ge=0, le=60, description="pump time constant, s")
    tau_in_s: float = Field(default=1.5, ge=0, le=60, description="inflow time constant, s")
    tau_out_s: float = Field(default=1.5, ge=0, le=60, description="outflow time constant, s")
    tau_m_s: float = Field(
        default=2.0, ge=0, le=60, description="level measurement time constant, s"
    )
    dead_time_s: float = Field(
        default=0.0,
        ge=0,
        le=120,
        description="transport delay of the measured level (a long sample line), s; a whole "
        "number of scans is applied (0 = the paper's rig)",
    )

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
    """Per tank: floats, or arrays of one shape (``stacked``)."""

    level_per_lpm: Any  # cm/s per L/min of net inflow
    out_lpm_per_sqrt_cm: Any  # L/min per sqrt(cm) of level, valve fully open
    f_max: Any
    inv_tau_p: Any
    inv_tau_in: Any
    inv_tau_out: Any
    inv_tau_m: Any
    height: Any


def stacked(params: Sequence[PlantParams]) -> _Coeffs:
    """The coefficients of several plants as arrays, a plant an element (the batch's)."""
    cols = zip(*(p.coeffs for p in params), strict=True)
    return _Coeffs(*(np.array(col, dtype=np.float64) for col in cols))


def _sqrt_pos(x: Any) -> Any:
    """sqrt(max(x, 0)), of a float or elementwise of an array."""
    if isinstance(x, np.ndarray):
        return np.sqrt(np.maximum(x, 0.0))
    return math.sqrt(x if x > 0.0 else 0.0)


class PlantState(NamedTuple):
    """The five states, in the order of the equations (floats, or arrays for a batch)."""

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
    bern = u.valve_pct * 0.01 * c.out_lpm_per_sqrt_cm * _sqrt_pos(level)
    return (
        (u.pump_cmd_pct - p) * c.inv_tau_p,
        (c.f_max * p * 0.01 - f_in) * c.inv_tau_in,
        (bern - f_out) * c.inv_tau_out,
        (f_in - f_out) * c.level_per_lpm,
        (level - meas) * c.inv_tau_m,
    )


def _coeffs(params: PlantParams | _Coeffs) -> _Coeffs:
    """The coefficients of ``params``, or ``params`` themselves if already folded."""
    return params if isinstance(params, _Coeffs) else params.coeffs


def _ahead(x: Any, h: float, k: Any) -> tuple[Any, Any, Any, Any, Any]:
    """x + h k, state by state (an RK4 stage)."""
    return (x[0] + h * k[0], x[1] + h * k[1], x[2] + h * k[2], x[3] + h * k[3], x[4] + h * k[4])


def step(
    state: PlantState, inputs: PlantInputs, dt: float, params: PlantParams | _Coeffs
) -> PlantState:
    """Advance the plant by ``dt`` seconds with the inputs held (classical RK4), then apply the
    tank's physical limits. ``params`` may be the coefficients already folded (a batch's)."""
    c = _coeffs(params)
    k1 = derivatives(state, inputs, c)
    h = 0.5 * dt
    k2 = derivatives(_ahead(state, h, k1), inputs, c)
    k3 = derivatives(_ahead(state, h, k2), inputs, c)
    k4 = derivatives(_ahead(state, dt, k3), inputs, c)
    p, f_in, f_out, level, meas = _ahead(state, dt / 6.0, _weighted(k1, k2, k3, k4))
    return PlantState(p, f_in, f_out, limit(level, 0.0, c.height), meas)


def _weighted(a: Any, b: Any, c: Any, d: Any) -> tuple[Any, Any, Any, Any, Any]:
    """a + 2 b + 2 c + d, state by state (RK4's weights)."""
    return (
        a[0] + 2.0 * b[0] + 2.0 * c[0] + d[0],
        a[1] + 2.0 * b[1] + 2.0 * c[1] + d[1],
        a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2],
        a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3],
        a[4] + 2.0 * b[4] + 2.0 * c[4] + d[4],
    )
