"""Metrics on signals with closed-form answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from loopmath.metrics import MetricsError, average, step_metrics


def test_first_order_response() -> None:
    # y = 5 (1 - exp(-t/tau)) towards sp = 5: e = exp(-t/tau); IAE -> tau, ISE -> tau/2, no overshoot
    tau, dt = 20.0, 0.01
    t = np.arange(0, 400, dt)
    y = 5 * (1 - np.exp(-t / tau))
    m = step_metrics(y, np.full_like(t, 5.0), y * 2, dt)
    assert m.iae == pytest.approx(tau, rel=1e-3)
    assert m.ise == pytest.approx(tau / 2, rel=1e-3)
    assert m.os_pct == 0.0
    assert m.tv == pytest.approx(1.0, rel=1e-6)
    assert m.st_s == pytest.approx(tau * math.log(20), abs=2 * dt)  # |e| <= 5 %: t = tau ln 20


def test_damped_oscillation_overshoot_and_total_variation() -> None:
    # e = exp(-a t) cos(w t): extrema at t_k = (k pi - atan(a/w)) / w, of size exp(-a t_k) w / sqrt(a^2 + w^2)
    a, w, dt = 0.05, 0.3, 0.001
    t = np.arange(0, 200, dt)
    e = np.exp(-a * t) * np.cos(w * t)
    y = 3 * (1 - e)
    u = np.where(t < 1, 0.0, 1.0) + 0.5 * np.where(t < 2, 0.0, 1.0)  # two moves: 1, then 0.5
    m = step_metrics(y, np.full_like(t, 3.0), u, dt)
    tk = (np.arange(1, 20) * math.pi - math.atan(a / w)) / w
    peaks = np.exp(-a * tk) * w / math.hypot(a, w)
    assert m.os_pct == pytest.approx(100 * peaks[0], rel=1e-4)
    assert m.tv_u == pytest.approx(1.5)  # total move 1.5 divided by the first move, 1
    assert m.tv == pytest.approx(
        1 + 2 * peaks[tk < 200].sum(), rel=1e-3
    )  # 1 down, then each swing twice


def test_down_steps_and_averages() -> None:
    t = np.arange(0, 100, 1.0)
    up = step_metrics(60 + 5 * (1 - np.exp(-t / 10)), np.full_like(t, 65), t * 0, 1.0)
    down = step_metrics(65 - 5 * (1 - np.exp(-t / 10)), np.full_like(t, 60), t * 0, 1.0)
    assert up.iae == pytest.approx(down.iae)
    assert up.step == 5 and down.step == -5
    assert average([up, down])["iae"] == pytest.approx(up.iae)


def test_never_settling_and_no_step() -> None:
    t = np.arange(0, 10, 1.0)
    m = step_metrics(np.zeros_like(t), np.ones_like(t), t * 0, 1.0)
    assert math.isnan(m.st_s)
    with pytest.raises(MetricsError, match="no step"):
        step_metrics(np.ones(5), np.ones(5), np.zeros(5), 1.0)
