"""Ms against python-control's stability margin on the same frequency data, closed forms, and
the closed loop's stability against its own simulation."""

from __future__ import annotations

import itertools
import math

import control
import numpy as np
import pytest

from loopmath.closed_loop import step_response
from loopmath.sensitivity import (
    encirclements,
    frequencies,
    loop_response,
    max_sensitivity,
    peak_sensitivity,
)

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


# held-out 4's step-test model (second lag), where the pretrained agent once wrote a tuning the
# peak of |S| passed (2.56) that is unstable on the tank
HELDOUT4 = {"k": 4.126, "tau": 221.38, "theta": 23.05, "tau2": 6.595}


def _grows(gains: dict[str, float], model: dict[str, float]) -> bool:
    """The model's own closed-loop step response (the same law, simulated) still growing at
    the end of 6000 s."""
    y = step_response(**gains, **model, horizon_s=6000.0)
    e = np.abs(y - 100.0)
    n = len(e)
    return not np.all(np.isfinite(y)) or e[-n // 6 :].max() > max(1.0, e[n // 2 : 2 * n // 3].max())


def test_an_unstable_loop_has_no_finite_ms_whatever_its_peak() -> None:
    unstable = {"kp": 3.781, "ki": 0.01056, "kd": 75.45}
    w = frequencies(1.0)
    L = loop_response(w, tf=0.1, dt=1.0, **unstable, **HELDOUT4)
    assert 2.0 < peak_sensitivity(L) < 3.0  # the peak alone looks like a robust loop
    assert encirclements(L) == 2 and _grows(unstable, HELDOUT4)
    assert max_sensitivity(**unstable, **HELDOUT4) == math.inf
    best = {"kp": 1.83, "ki": 0.00614, "kd": 28.7}  # the tank's robust best
    assert max_sensitivity(**best, **HELDOUT4) == pytest.approx(2.48, abs=0.01)
    assert not _grows(best, HELDOUT4)


@pytest.mark.parametrize("model", [HELDOUT4, PAPER], ids=["heldout4", "paper"])
def test_ms_is_infinite_exactly_where_the_simulated_loop_grows(model: dict[str, float]) -> None:
    unstable = 0
    for kp, ti, td in itertools.product((0.5, 2.0, 6.0, 20.0), (30.0, 300.0), (0.0, 10.0, 40.0)):
        g = {"kp": kp, "ki": kp / ti, "kd": kp * td}
        inf = math.isinf(max_sensitivity(**g, **model))
        assert inf == _grows(g, model), g
        unstable += inf
    assert 4 <= unstable <= 20  # both sides of the boundary are tried
