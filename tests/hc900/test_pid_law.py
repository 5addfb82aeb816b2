"""The incremental law against sequences worked out by hand (see the comments)."""

from __future__ import annotations

import pytest

from hc900 import pid_law as pid
from hc900.pid_law import LoopGains


def run(
    gains: LoopGains,
    state: pid.PidState,
    samples: list[tuple[float, float]],
    dt: float,
    lo: float,
    hi: float,
) -> list[tuple[float, float]]:
    out = []
    for y, sp in samples:
        state, u = pid.step(state, y, sp, gains, dt, lo, hi)
        out.append((u, state.u_hat))
    return out


def test_pid_with_filtered_derivative_by_hand() -> None:
    g = LoopGains(kp=2.0, ki=0.5, kd=0.1, ktau=0.5, tf=0.2)
    s0 = pid.initial_state(y=0.0, y_sp=0.0, u=0.0)
    got = run(g, s0, [(0.0, 1.0), (0.5, 1.0), (0.8, 1.0)], dt=1.0, lo=0.0, hi=10.0)
    # 1: e=1, de=1, dyf=0, d2yf=0           -> 2*1 + 0.5*1 = 2.5
    # 2: e=.5, de=-.5, dyf=.8*.5=.4, d2yf=.4 -> -1 + .25 - .04 + 2.5 = 1.71
    # 3: e=.2, de=-.3, dyf=.2*.4+.8*.3=.32, d2yf=-.08 -> -.6 + .1 + .008 + 1.71 = 1.218
    assert [u for u, _ in got] == pytest.approx([2.5, 1.71, 1.218], abs=1e-12)


def test_saturation_and_anti_windup_by_hand() -> None:
    g = LoopGains(kp=4.0, ki=1.0, kd=0.0, ktau=0.5, tf=0.0)
    s0 = pid.initial_state(y=0.0, y_sp=0.0, u=1.0)
    got = run(g, s0, [(0.0, 1.0), (0.0, 1.0), (2.0, 1.0)], dt=0.5, lo=0.0, hi=2.0)
    # 1: 4*1 + 1*.5*1 + 0 + 1 = 5.5 -> u = 2 (eu = 3.5)
    # 2: 0 + .5 + .5*.5*3.5 + 2 = 3.375 -> u = 2 (eu = 1.375)
    # 3: 4*(-2) + .5*(-1) + .25*1.375 + 2 = -6.15625 -> u = 0
    assert got == [
        pytest.approx((2.0, 5.5)),
        pytest.approx((2.0, 3.375)),
        pytest.approx((0.0, -6.15625)),
    ]


def test_without_ktau_the_excess_is_forgotten() -> None:
    g = LoopGains(kp=4.0, ki=1.0, kd=0.0, ktau=0.0, tf=0.0)
    s0 = pid.initial_state(y=0.0, y_sp=0.0, u=1.0)
    got = run(g, s0, [(0.0, 1.0), (0.0, 1.0)], dt=0.5, lo=0.0, hi=2.0)
    assert got[1] == pytest.approx((2.0, 2.5))  # 0 + .5 + 0 + 2


def test_features_are_what_the_gains_multiply() -> None:
    s = pid.PidState(y=1.0, e=0.5, dyf=0.2, u=3.0, u_hat=3.4)
    f, dyf = pid.features(s, y=1.3, y_sp=2.0, dt=0.5, tf=0.25)
    # e = .7, de = .2; dyf = .25*.2 + .75*(.3/.5) = .5; d2yf = (.5-.2)/.5 = .6; eu = .4
    assert tuple(f) == pytest.approx((0.2, 0.35, -0.6, 0.2, 3.0))
    assert dyf == pytest.approx(0.5)
    g = pid.LoopGains(kp=1.5, ki=0.3, kd=0.2, ktau=0.7, tf=0.25)
    _, u = pid.step(s, 1.3, 2.0, g, 0.5, -100.0, 100.0)
    assert u == pytest.approx(1.5 * 0.2 + 0.3 * 0.35 - 0.2 * 0.6 + 0.7 * 0.2 + 3.0)


def test_manual_to_auto_is_bumpless() -> None:
    g = LoopGains(kp=4.0, ki=0.1, kd=0.04, ktau=0.1, tf=0.1)
    s = pid.initial_state(y=50.0, y_sp=55.0, u=10.0)
    for _ in range(5):  # operator holds 30 % while the PV sits 5 % below SP
        s = pid.track(s, 50.0, 55.0, 30.0, 1.0, g.tf)
    s, u = pid.step(s, 50.0, 55.0, g, 1.0, 0.0, 100.0)
    # no proportional kick, no derivative kick: only one sample of integral action
    assert u == pytest.approx(30.0 + 0.1 * 1.0 * 5.0)


def test_a_dither_steps_the_output_and_the_next_increment_starts_from_it() -> None:
    g = LoopGains(kp=2.0, ki=0.5, kd=0.0, ktau=0.0, tf=0.0)
    s0 = pid.initial_state(y=0.0, y_sp=0.0, u=5.0)
    s1, u1 = pid.step(s0, 0.0, 0.0, g, 1.0, 0.0, 10.0, dither=0.75)
    assert u1 == 5.75  # at rest the law adds nothing: the step is the dither alone
    _, u2 = pid.step(s1, 0.0, 0.0, g, 1.0, 0.0, 10.0)
    assert u2 == 5.75  # it stays: the increment after it starts from the dithered output
    _, u_sat = pid.step(s0, 0.0, 0.0, g, 1.0, 0.0, 5.5, dither=0.75)
    assert u_sat == 5.5  # and it saturates like any other increment


def test_features_of_samples_are_the_scalar_features_in_a_row() -> None:
    """Recorded samples -> observations: the same numbers as stepping ``features`` through them,
    starting from a state whose slope is 0; fewer than two samples give none."""
    import numpy as np

    rng = np.random.default_rng(1)
    y, sp = 50 + rng.normal(0, 1, 30), np.full(30, 52.0)
    u, u_hat = 30 + rng.normal(0, 2, 30), 30 + rng.normal(0, 2, 30)
    obs = pid.features_of_samples(y, sp, u, u_hat, 0.5, 0.3)
    state = pid.PidState(y[0], sp[0] - y[0], 0.0, u[0], u_hat[0])
    for t in range(1, 30):
        f, dyf = pid.features(state, y[t], sp[t], 0.5, 0.3)
        assert tuple(obs[t - 1]) == tuple(f)
        state = pid.PidState(y[t], sp[t] - y[t], dyf, u[t], u_hat[t])
    assert pid.features_of_samples(y[:1], sp[:1], u[:1], u_hat[:1], 0.5, 0.3).shape == (0, 5)
