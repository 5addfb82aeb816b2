"""The plant's integrator against scipy, its limits, and its steady state."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from twotank import plant
from twotank.plant import PlantInputs, PlantParams, PlantState


def test_steady_state_stays_put() -> None:
    p = PlantParams()
    x = p.steady_state(60.0)
    u = PlantInputs(x.pump_pct)
    for _ in range(1000):
        x = plant.step(x, u, 0.1, p)
    assert_allclose(tuple(x), tuple(p.steady_state(60.0)), atol=1e-9)


def test_rk4_matches_solve_ivp_over_a_long_mixed_run() -> None:
    p = PlantParams()
    c = p.coeffs
    dt = 0.1
    rng = np.random.default_rng(7)
    # 20 phases of 30 s: random pump commands around the operating point, valve changes too
    phases = [
        PlantInputs(float(rng.uniform(14, 21)), float(rng.choice([100.0, 90.0, 80.0])))
        for _ in range(20)
    ]
    x = p.steady_state(60.0)
    ref = np.array(x, dtype=float)
    worst = 0.0
    for u in phases:
        for _ in range(300):
            x = plant.step(x, u, dt, p)
        sol = solve_ivp(
            lambda t, y, u=u: plant.derivatives(tuple(y), u, c),
            (0.0, 30.0),
            ref,
            method="DOP853",
            rtol=1e-11,
            atol=1e-11,
        )
        ref = sol.y[:, -1]
        assert 1.0 < ref[3] < 99.0, "the run must stay clear of the tank limits"
        worst = max(worst, float(np.max(np.abs(np.array(x) - ref))))
    assert worst < 1e-8, worst


def test_level_never_leaves_the_tank() -> None:
    p = PlantParams()
    full = PlantState(100.0, 60.0, 10.0, 99.9, 99.9)
    for _ in range(200):
        full = plant.step(full, PlantInputs(100.0), 0.1, p)
    assert full.level_cm == p.height_cm
    empty = PlantState(0.0, 0.0, 5.0, 0.1, 0.1)
    for _ in range(200):
        empty = plant.step(empty, PlantInputs(0.0), 0.1, p)
    assert empty.level_cm == 0.0


@pytest.mark.parametrize("valve", [100.0, 50.0])
def test_valve_scales_the_outflow(valve: float) -> None:
    p = PlantParams()
    x = p.steady_state(60.0, valve_pct=valve)
    full = p.steady_state(60.0)
    assert x.outflow_lpm == pytest.approx(full.outflow_lpm * valve / 100)
    d = plant.derivatives(x, PlantInputs(x.pump_pct, valve), p.coeffs)
    assert d == pytest.approx((0, 0, 0, 0, 0), abs=1e-12)


def test_small_step_matches_the_linearisation() -> None:
    """Around 60 cm, a small inflow step follows the linear model's gain and time constant."""
    p = PlantParams()
    c = p.coeffs
    x0 = p.steady_state(60.0)
    q0 = x0.outflow_lpm
    tau_level = 2 * 60.0 / (q0 * c.level_per_lpm)  # s
    gain = 2 * 60.0 / q0  # cm per L/min
    dq = 0.01 * q0
    x = x0
    dp = 100 * dq / c.f_max
    for _ in range(int(5 * tau_level / 0.1)):
        x = plant.step(x, PlantInputs(x0.pump_pct + dp), 0.1, p)
    assert x.level_cm - 60.0 == pytest.approx(gain * dq * (1 - np.exp(-5)), rel=0.02)
