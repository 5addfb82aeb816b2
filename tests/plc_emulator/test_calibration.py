"""The default plant reproduces the paper's FOPDT model from loop 1's output to its PV.

With loop 1 in manual, its output (the flow setpoint in % of the flow span) is stepped up and
down by 2 % from rest at 60 cm, the flow loop running at the paper's settings; one FOPDT model
fitted to both steps must lie within 10 % of K = 3.44 cm/%, tau = 301.19 s, theta = 9.21 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from plc_emulator.config import EmulatorConfig
from plc_emulator.scan import ScanEngine
from tests.plc_emulator.helpers import write_tag

PAPER = {"K": 3.44, "tau": 301.19, "theta": 9.21}


def step_response(du: float, seconds: float = 2400.0) -> tuple[np.ndarray, np.ndarray]:
    engine = ScanEngine(EmulatorConfig(seed=0))
    u0 = engine.image.values["loop1.out"]
    write_tag(engine.image, "loop1.auto", 0)
    write_tag(engine.image, "loop1.out", u0 + du)
    n = int(seconds / engine.dt)
    y = np.empty(n)
    for i in range(n):
        engine.advance(1)
        y[i] = engine.image.values["loop1.pv"]
    return np.arange(1, n + 1) * engine.dt, y


def fopdt(t: np.ndarray, k: float, tau: float, theta: float, du: float) -> np.ndarray:
    return k * du * np.where(t > theta, 1.0 - np.exp(-(t - theta) / tau), 0.0)


def test_flow_setpoint_step_fits_the_papers_fopdt() -> None:
    runs = [(du, *step_response(du)) for du in (2.0, -2.0)]

    def residual(q: np.ndarray) -> np.ndarray:
        return np.concatenate([60.0 + fopdt(t, q[0], q[1], q[2], du) - y for du, t, y in runs])

    fit = least_squares(residual, x0=[1.0, 100.0, 1.0], bounds=([0, 1, 0], [100, 5000, 100]))
    k, tau, theta = fit.x
    assert k == pytest.approx(PAPER["K"], rel=0.10)
    assert tau == pytest.approx(PAPER["tau"], rel=0.10)
    assert theta == pytest.approx(PAPER["theta"], rel=0.10)
    # The tank is nonlinear (outflow ~ sqrt(level)): up and down steps differ a little, but one
    # linear model must still describe both to within 3 % of the response.
    rms = float(np.sqrt(np.mean(fit.fun**2)))
    assert rms < 0.03 * k * 2.0, f"FOPDT fit is poor: rms {rms:.3f} cm"
