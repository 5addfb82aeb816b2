"""The live sensitivity test's estimate, on a sampled loop whose S is known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hc900.pid_law import LoopGains, PidState, step
from loopmath.sensitivity import controller_response
from loopmath.sine_test import frequencies, peak, setpoint_amplitude, sine_point, snapped

KP, KI, KD, TF, DT = 3.0, 0.03, 6.0, 0.1, 1.0
A, DELAY = math.exp(-DT / 60.0), 4  # y+ = a y + b u, four samples late
B = 1.5 * (1 - A)  # a static gain of 1.5


def process(w: float) -> complex:
    z = complex(np.exp(1j * w * DT))
    return B * z ** (-1 - DELAY) / (1 - A / z)


def closed_loop(w: float, amp: float, n: int, noise: float = 0.0, seed: int = 0) -> tuple[list[float], list[float]]:
    """PV and output (both % units) of the PID law on that process, the setpoint a sine."""
    rng = np.random.default_rng(seed)
    g = LoopGains(KP, KI, KD, 0.0, TF)
    st = PidState(0.0, 0.0, 0.0, 50.0, 50.0)
    x, line = 0.0, [50.0] * DELAY
    ys, us = [], []
    for k in range(n):
        y = x + noise * rng.standard_normal()
        st, u = step(st, y, amp * math.sin(w * k * DT), g, DT, -1e9, 1e9)
        ys.append(y)
        us.append(u)
        line.append(u)
        x = A * x + B * (line.pop(0) - 50.0)
    return ys, us


@pytest.mark.parametrize("w", [0.02, 0.06, 0.15])
def test_it_measures_s_of_a_known_loop(w: float) -> None:
    ws, per = snapped(w, DT)
    assert abs(ws - w) / w < 0.05 and per * ws * DT == pytest.approx(2 * math.pi)
    amp = setpoint_amplitude(1.0, ws, kp=KP, ki=KI, dt=DT)
    ys, us = closed_loop(ws, amp, 12 * per)
    pt = sine_point(ys[4 * per :], us[4 * per :], w=ws, dt=DT, per_period=per, kp=KP, ki=KI,
                    kd=KD, tf=TF)  # fmt: skip
    c = complex(controller_response(np.array([ws]), kp=KP, ki=KI, kd=KD, tf=TF, dt=DT)[0])
    want = 1.0 / (1.0 + c * process(ws))
    assert pt.p == pytest.approx(process(ws), rel=1e-3)
    assert abs(pt.s) == pytest.approx(abs(want), rel=1e-3) and pt.periods == 8
    assert 0.2 < pt.out_amp < 3.0  # about the 1 % asked for, times |S|


def test_noise_gives_an_error_bar_that_covers_the_truth() -> None:
    ws, per = snapped(0.06, DT)
    c = complex(controller_response(np.array([ws]), kp=KP, ki=KI, kd=KD, tf=TF, dt=DT)[0])
    want = abs(1.0 / (1.0 + c * process(ws)))
    amp = setpoint_amplitude(1.0, ws, kp=KP, ki=KI, dt=DT)
    ys, us = closed_loop(ws, amp, 14 * per, noise=0.05, seed=3)
    pt = sine_point(ys[2 * per :], us[2 * per :], w=ws, dt=DT, per_period=per, kp=KP, ki=KI,
                    kd=KD, tf=TF)  # fmt: skip
    assert 0 < pt.s_abs_se < 0.05 and abs(abs(pt.s) - want) < 4 * pt.s_abs_se


def test_frequencies_peak_and_bad_input() -> None:
    fs = frequencies(0.05, 8, DT)
    assert len(fs) == 8 and fs == sorted(fs) and fs[0] == pytest.approx(0.015, rel=0.05)
    assert all(snapped(w, DT)[0] == pytest.approx(w) for w in fs)
    with pytest.raises(ValueError, match="at least 2 frequencies"):
        frequencies(0.05, 1, DT)
    with pytest.raises(ValueError, match="must be > 0"):
        snapped(0.0, DT)
    with pytest.raises(ValueError, match="at least 2 whole periods"):
        sine_point([0.0] * 30, [0.0] * 30, w=0.3, dt=DT, per_period=21, kp=1, ki=0, kd=0, tf=0)
    with pytest.raises(ValueError, match="no frequencies"):
        peak([])
