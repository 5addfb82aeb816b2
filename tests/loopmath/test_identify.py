"""The loop's model from closed-loop data (loopmath.identify), and the two lags in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from loopmath import identify
from loopmath.closed_loop import _two_lags
from loopmath.identify import IdentificationError
from loopmath.model import LoopModel

TRUE = LoopModel(k=3.4, tau=300.0, tau2=6.0, theta=5.0)


@pytest.mark.parametrize(("k", "tau", "tau2"), [(3.4, 300.0, 5.8), (1.0, 10.0, 10.0 * (1 - 1e-8)), (2.0, 5.0, 50.0)])
def test_two_lags_in_closed_form_match_the_matrix_exponential(k: float, tau: float, tau2: float) -> None:
    flow = _two_lags(k, tau, tau2)
    a = np.array([[-1 / tau, 0], [1 / tau2, -1 / tau2]])
    b = np.array([k / tau, 0])
    for h in (0.0, 0.37, 1.0):
        m = np.zeros((3, 3))
        m[:2, :2], m[:2, 2] = a * h, b * h
        e = expm(m)
        phi, gamma = flow(h)
        assert np.allclose(phi, e[:2, :2], atol=1e-12) and np.allclose(gamma, e[:2, 2], atol=1e-12)


def _record(seed: int, hours: float = 4.0, noise: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """A loop's output (random moves every few minutes, as a PID's under operators' moves would
    look) and the PV the true model gives, with noise."""
    rng = np.random.default_rng(seed)
    n = int(hours * 3600)
    u = np.repeat(rng.uniform(25, 45, n // 300 + 1), 300)[:n]
    u += np.convolve(rng.normal(0, 0.5, n), np.ones(20) / 20, mode="same")
    y = 60.0 + identify.simulate(u, TRUE, 1.0) + rng.normal(0, noise, n)
    return u, y


def test_the_model_is_recovered_from_operating_data() -> None:
    u, y = _record(0)
    fit = identify.fit(identify.windows(u, y, [(0, len(u))], dt=1.0), dt=1.0, bootstrap=3)
    m = fit.model
    assert m.k == pytest.approx(TRUE.k, rel=0.02) and m.tau == pytest.approx(TRUE.tau, rel=0.03)
    assert m.tau2 + m.theta == pytest.approx(TRUE.tau2 + TRUE.theta, abs=1.0)
    assert fit.r2 > 0.999 and fit.dropped == 0 and len(fit.boot) == 3
    lo, hi = fit.spread()["k_pct_per_pct"]
    assert lo <= hi and lo == pytest.approx(TRUE.k, rel=0.03)


def test_a_window_with_an_unmeasured_load_change_is_left_out() -> None:
    u, y = _record(1)
    u[4800:7200] = u[4799]  # a quiet stretch (the PV settled, no move) ...
    y = 60.0 + identify.simulate(u, TRUE, 1.0) + np.random.default_rng(2).normal(0, 0.01, len(u))
    y[5000:5600] += 3.0 * (1 - np.exp(-np.arange(600) / 60.0))  # ... in which a load moves the PV
    y[5600:] += 3.0
    fit = identify.fit(identify.windows(u, y, [(0, len(u))], dt=1.0), dt=1.0)
    assert fit.dropped == 1
    assert fit.model.k == pytest.approx(TRUE.k, rel=0.02)
    # where the output moves within the same window, the load's share is small: the window is kept
    # and the model is not pulled off by it
    u2, y2 = _record(1)
    y2[5000:5600] += 3.0 * (1 - np.exp(-np.arange(600) / 60.0))
    y2[5600:] += 3.0
    fit2 = identify.fit(identify.windows(u2, y2, [(0, len(u2))], dt=1.0), dt=1.0)
    assert fit2.model.k == pytest.approx(TRUE.k, rel=0.02)


def test_data_without_movement_are_refused() -> None:
    u = np.full(4000, 30.0)
    with pytest.raises(IdentificationError, match="never moved"):
        identify.fit(identify.windows(u, u * 2, [(0, 4000)], dt=1.0), dt=1.0)
    with pytest.raises(IdentificationError, match="at least 2"):
        identify.fit(identify.windows(u[:600], u[:600], [(0, 600)], dt=1.0), dt=1.0)


def test_the_predicted_evaluation_ranks_tunings_as_the_rig_does() -> None:
    slow = identify.predicted_iae(3.0, 0.0257, 0.0, TRUE, out_pct=35.0)
    fast = identify.predicted_iae(7.0, 0.026, 20.0, TRUE, out_pct=35.0)
    assert 0 < fast < slow and math.isfinite(slow)
    # far past the stability margin the output limits hold it to a limit cycle: far worse
    assert identify.predicted_iae(400.0, 5.0, 0.0, TRUE, out_pct=35.0) > 2 * slow
