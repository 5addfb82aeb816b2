"""The model's setpoint-step response in time (loopmath.closed_loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hc900 import pid_law
from loopmath.closed_loop import overshoot_pct, step_response

MODEL = {"k": 3.44, "tau": 301.19, "theta": 9.21}


def _fine(
    kp: float, ki: float, kd: float, *, theta: float, sub: int = 100, horizon: int = 300
) -> np.ndarray:
    """The same loop, the plant integrated exactly on a grid ``sub`` times finer than the PLC's
    sample, the delayed held input looked up on that grid: no discrete plant formula shared."""
    k, tau, h = MODEL["k"], MODEL["tau"], 1.0 / sub
    lag = round(theta / h)
    assert abs(lag * h - theta) < 1e-9
    gains = pid_law.LoopGains(kp, ki, kd, 0.0, 0.1)
    state, x, us, y = pid_law.initial_state(0.0, 0.0, 0.0), 0.0, [], [0.0]
    a = math.exp(-h / tau)
    for _ in range(horizon):
        state, u = pid_law.step(state, x, 100.0, gains, 1.0, -math.inf, math.inf)
        us.append(u)
        for j in range(sub):
            idx = (len(us) - 1) * sub + j - lag  # fine step's time minus theta, in fine steps
            held = us[idx // sub] if idx >= 0 else 0.0
            x = a * x + k * (1 - a) * held
        y.append(x)
    return np.array(y)


@pytest.mark.parametrize("theta", [9.21, 3.0, 0.5])
def test_the_discrete_plant_is_the_continuous_one_behind_the_hold(theta: float) -> None:
    g = (4.0, 0.0667, 0.04)
    y = step_response(kp=g[0], ki=g[1], kd=g[2], k=MODEL["k"], tau=MODEL["tau"], theta=theta,
                      horizon_s=300.0)  # fmt: skip
    assert y == pytest.approx(_fine(*g, theta=theta), abs=1e-9)


def test_dead_time_and_steady_state() -> None:
    # theta = 3 samples: the step's first output reaches the plant at t = 3 s, so the PV moves
    # from sample 4; a P-only loop settles at K kp / (1 + K kp) of the step
    kp = 0.5
    y = step_response(kp=kp, ki=0.0, kd=0.0, k=MODEL["k"], tau=MODEL["tau"], theta=3.0,
                      horizon_s=6000.0)  # fmt: skip
    assert np.all(y[:4] == 0.0) and y[4] > 0.0
    assert y[-1] == pytest.approx(100 * MODEL["k"] * kp / (1 + MODEL["k"] * kp), rel=1e-6)
    assert overshoot_pct(y) == 0.0


def test_overshoot_of_the_paper_s_tunings_as_the_rig_measured_them() -> None:
    # the rig's % OS on the evaluation sequence (bench.objective, noise-free) against the model's
    rig = {(2.0, 2 / 60, 0.02): 26.3, (6.958, 0.018575, 20.0): 7.65, (3.545, 0.1149, 0.012): 47.7}
    for (kp, ki, kd), os_rig in rig.items():
        y = step_response(kp=kp, ki=ki, kd=kd, **MODEL)
        assert overshoot_pct(y) == pytest.approx(os_rig, abs=2.0)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="theta"):
        step_response(kp=1.0, ki=0.0, kd=0.0, k=1.0, tau=10.0, theta=-1.0)


def _fine_two_lags(
    kp: float, ki: float, kd: float, *, tau2: float, theta: float, sub: int = 200,
    horizon: int = 300,
) -> np.ndarray:  # fmt: skip
    """:func:`_fine` with a second lag behind the first, each fine step's second lag driven by
    the first's mean over the step (exact for the first, second order for the second)."""
    k, tau, h = MODEL["k"], MODEL["tau"], 1.0 / sub
    lag = round(theta / h)
    gains = pid_law.LoopGains(kp, ki, kd, 0.0, 0.1)
    state, x1, x2, us, y = pid_law.initial_state(0.0, 0.0, 0.0), 0.0, 0.0, [], [0.0]
    a1, a2 = math.exp(-h / tau), math.exp(-h / tau2)
    for _ in range(horizon):
        state, u = pid_law.step(state, x2, 100.0, gains, 1.0, -math.inf, math.inf)
        us.append(u)
        for j in range(sub):
            idx = (len(us) - 1) * sub + j - lag
            held = us[idx // sub] if idx >= 0 else 0.0
            x1_next = a1 * x1 + k * (1 - a1) * held
            x2 = a2 * x2 + (1 - a2) * 0.5 * (x1 + x1_next)
            x1 = x1_next
        y.append(x2)
    return np.array(y)


@pytest.mark.parametrize(("tau2", "theta"), [(5.77, 4.78), (20.0, 0.5), (2.0, 9.0)])
def test_the_second_lag_is_the_continuous_plant_behind_the_hold(tau2: float, theta: float) -> None:
    g = (6.958, 0.018575, 20.0)  # derivative-heavy: the fast lag matters most here
    y = step_response(kp=g[0], ki=g[1], kd=g[2], k=MODEL["k"], tau=MODEL["tau"], tau2=tau2,
                      theta=theta, horizon_s=300.0)  # fmt: skip
    fine = _fine_two_lags(*g, tau2=tau2, theta=theta)
    assert np.max(np.abs(y - fine)) < 1e-3 * np.max(np.abs(fine))


def test_a_vanishing_second_lag_is_the_fopdt_model() -> None:
    g = {"kp": 4.0, "ki": 0.0667, "kd": 0.04}
    y1 = step_response(**g, **MODEL)
    y2 = step_response(**g, **MODEL, tau2=1e-6)
    assert y2 == pytest.approx(y1, abs=1e-4)
    with pytest.raises(ValueError, match="tau2"):
        step_response(**g, **MODEL, tau2=-1.0)


@pytest.mark.parametrize("tau2", [0.0, 5.77])
def test_compiled_loop_is_the_python_loop(tau2: float) -> None:
    """The closed loop numba compiles (loopmath.jit) and the Python function it compiles give
    the same response, saturation and dead time included."""
    from loopmath import closed_loop, jit, sampled

    kw = {"kp": 7.0, "ki": 0.017, "kd": 26.0, "k": 3.41, "tau": 301.0, "theta": 4.78,
          "tau2": tau2, "u_range": 300.0}  # fmt: skip
    compiled = closed_loop.step_response(**kw)
    compiled_load = closed_loop.load_response(**kw)
    assert closed_loop._engine() is jit.closed_loop
    closed_loop._LOOP[:] = [sampled.closed_loop]
    try:
        python = closed_loop.step_response(**kw)
        python_load = closed_loop.load_response(**kw)
    finally:
        closed_loop._LOOP.clear()
    assert np.max(np.abs(compiled - python)) < 1e-9
    assert np.max(np.abs(compiled_load - python_load)) < 1e-9
    assert 50.0 < compiled[-1] < 100.0  # held back by the output limit: the law ran, saturated


@pytest.mark.parametrize(("kp", "ki", "tau2"), [(3.0, 0.02, 5.8), (2.0, 0.05, 0.0)])
def test_a_settling_pi_loop_integrates_a_load_to_its_size_over_ki(
    kp: float, ki: float, tau2: float
) -> None:
    """For a load L at the plant's input, a PI loop that settles integrates the error to
    L / ki (the integral action alone must take the load up): the load step's arithmetic."""
    from loopmath.closed_loop import load_response

    y = load_response(kp=kp, ki=ki, kd=0.0, k=3.47, tau=304.0, theta=4.7, tau2=tau2,
                      horizon_s=4000.0)  # fmt: skip
    assert y[0] == 0.0 and np.max(y) > 1.0  # the load pushed the PV off its setpoint
    assert abs(y[-1]) < 1e-6  # and the loop brought it back
    assert np.sum(y) * 1.0 == pytest.approx(100.0 / ki, rel=1e-3)
