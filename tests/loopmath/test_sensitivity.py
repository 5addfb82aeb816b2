"""Ms against python-control's stability margin on the same frequency data, and closed forms."""

from __future__ import annotations

import control
import numpy as np
import pytest

from loopmath.sensitivity import frequencies, loop_response, max_sensitivity

PAPER = {"k": 3.44, "tau": 301.19, "theta": 9.21}


@pytest.mark.parametrize(
    "gains",
    [
        {"kp": 2.997, "ki": 2.997 / 116.8, "kd": 0.0},  # SIMC Tc = 20
        {"kp": 4.0, "ki": 4 / 60, "kd": 0.04},  # the paper's start
        {"kp": 5.6, "ki": 0.019, "kd": 0.45},  # what our agent ends with
    ],
)
def test_ms_is_one_over_pythoncontrols_stability_margin(gains: dict[str, float]) -> None:
    w = frequencies(1.0)
    L = loop_response(w, tf=0.1, dt=1.0, **gains, **PAPER)
    _, _, sm, _, _, _ = control.stability_margins(control.frd(L, w))
    # python-control interpolates between frequency points when it looks for the smallest |1 + L|
    assert max_sensitivity(**gains, **PAPER, w=w) == pytest.approx(1.0 / sm, rel=1e-4)


def test_simc_ms_is_in_the_papers_range() -> None:
    ms = max_sensitivity(kp=2.997, ki=2.997 / 116.8, kd=0.0, **PAPER)
    assert 1.1 < ms < 1.5  # the paper reports 1.25 for SIMC Tc = 20


def test_proportional_control_of_a_lag_without_delay() -> None:
    # L = kp K / (tau s + 1), no delay, fast sampling: |S| = |(tau jw + 1) / (tau jw + 1 + kp K)| <= 1,
    # approached at high frequency
    ms = max_sensitivity(kp=1.0, ki=0.0, kd=0.0, k=2.0, tau=100.0, theta=0.0, dt=0.01)
    assert ms == pytest.approx(1.0, abs=0.02)


def test_more_gain_less_robust() -> None:
    lo = max_sensitivity(kp=2.0, ki=0.02, kd=0.0, **PAPER)
    hi = max_sensitivity(kp=8.0, ki=0.02, kd=0.0, **PAPER)
    assert hi > lo > 1.0
    assert np.isfinite(hi)


def test_a_second_lag_against_pythoncontrol_and_in_the_limit() -> None:
    """The second lag: python-control's margin on the same frequency data, the FOPDT model
    as tau2 -> 0, and less Ms than the FOPDT model whose delay holds the same lag (the
    rig's roll-off: its Ms for the best PID is 1.47, bench.rig_ms)."""
    best = {"kp": 6.958, "ki": 0.018575, "kd": 20.0}
    lag = {"k": 3.41, "tau": 301.1, "tau2": 5.77, "theta": 4.78}
    w = frequencies(1.0)
    L = loop_response(w, tf=0.1, dt=1.0, **best, **lag)
    _, _, sm, _, _, _ = control.stability_margins(control.frd(L, w))
    assert max_sensitivity(**best, **lag, w=w) == pytest.approx(1.0 / sm, rel=1e-4)
    assert max_sensitivity(**best, **{**lag, "tau2": 1e-9}) == pytest.approx(
        max_sensitivity(**best, k=3.41, tau=301.1, theta=4.78), rel=1e-6
    )
    as_delay = max_sensitivity(**best, k=3.41, tau=301.1, theta=4.78 + 5.77)
    assert 1.0 < max_sensitivity(**best, **lag) < as_delay - 0.3
