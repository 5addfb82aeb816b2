"""The oracle: a direct search that finds a known optimum from far away, within the HC900's
limits, and the best PID of the paper's rig from its step test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hc900 import Tuning
from loopmath.closed_loop import overshoot_pct, step_response
from loopmath.oracle import Oracle, feasible_gains, model_optimum, starts_from_models
from loopmath.sensitivity import max_sensitivity
from loopmath.tuning_rules import simc_pi
from twotank import batch
from twotank.tank import Tank

OPT = Tuning(kp=7.0, ki=0.017, kd=30.0)


def bowl(g: Tuning) -> tuple[float, float]:
    """IAE 18 at OPT, quadratic in log kp, log ki and log(kd + 1); %OS grows with ki."""
    d = [math.log(g.kp / OPT.kp), math.log(g.ki / OPT.ki), math.log((g.kd + 1) / (OPT.kd + 1))]
    return 18.0 + 10 * d[0] ** 2 + 10 * d[1] ** 2 + 3 * d[2] ** 2, 400.0 * g.ki


def run(o: Oracle, f: object = bowl) -> Oracle:
    while not o.done:
        g = o.ask()
        o.tell(g, *f(g))  # type: ignore[operator]
    return o


def test_it_walks_to_an_optimum_far_from_its_start() -> None:
    """From a start 5x off in kp and ki and 30x in kd, 80 evaluations reach the optimum."""
    far = Tuning(kp=OPT.kp / 5, ki=OPT.ki / 5, kd=OPT.kd / 30)
    o = run(Oracle(budget=80, starts=[far]))
    assert len(o.trials) <= 80
    assert o.best.feasible
    assert o.best.iae < 18.05
    assert o.best.gains.kd == pytest.approx(OPT.kd, rel=0.15)


def test_the_overshoot_limit_binds_and_kd_reaches_zero() -> None:
    """With ki held under 4 % OS (ki <= 0.01) and an optimum at kd = 0, it ends there."""

    def no_d(g: Tuning) -> tuple[float, float]:
        iae, os_ = bowl(g)
        d = math.log((g.kd + 1) / (OPT.kd + 1))
        return iae - 3 * d**2 + 5 * g.kd / 30, os_  # no kd bowl: kd costs

    o = run(Oracle(budget=80, max_os=4.0, starts=[Tuning(kp=3.0, ki=0.005, kd=5.0)]), no_d)
    b = o.best
    assert b.feasible and b.os_pct <= 4.0
    assert b.gains.ki == pytest.approx(0.01, rel=0.05)
    assert b.gains.kd < 0.1


def test_every_tuning_it_asks_for_is_one_an_hc900_holds() -> None:
    o = run(Oracle(budget=60, starts=[Tuning(kp=900.0, ki=900 * 49 / 60, kd=1e4)]))
    for t in o.trials:
        g = t.gains
        assert 0.1 <= g.kp <= 1000
        assert 0.02 <= 60 * g.ki / g.kp <= 50
        assert 0 <= g.kd <= 600 * g.kp
    assert feasible_gains(0.01, 0.0, -1.0) == Tuning(kp=0.1, ki=0.1 * 0.02 * (1 + 1e-6) / 60, kd=0.0)


def test_starts_come_first_deduplicated_and_misuse_is_refused() -> None:
    a, b = Tuning(kp=2.0, ki=0.02, kd=1.0), Tuning(kp=3.0, ki=0.03, kd=0.0)
    o = Oracle(budget=5, starts=[a, a, b])
    g1 = o.ask()
    with pytest.raises(RuntimeError, match="tell"):
        o.ask()
    with pytest.raises(RuntimeError, match="what ask"):
        o.tell(b, 1.0, 0.0)
    o.tell(g1, *bowl(g1))
    g2 = o.ask()
    assert (g1, g2) == (a, b)
    o.tell(g2, *bowl(g2))
    assert [t.phase for t in o.trials] == ["start", "start"]
    assert o.ask() != a  # the third is the search's
    with pytest.raises(ValueError, match="budget"):
        Oracle(budget=0, starts=[a])
    with pytest.raises(ValueError, match="start"):
        Oracle(budget=5)


def test_the_models_optimum_honours_its_limits_and_beats_simc_on_the_model() -> None:
    # the soft-PLC's step test: K 3.52, tau 313 s, tau2 4.39 s, theta 5.47 s
    m = {"k": 3.52, "tau": 313.0, "tau2": 4.39, "theta": 5.47}
    g = model_optimum(**m, max_ms=1.6)
    y = step_response(kp=g.kp, ki=g.ki, kd=g.kd, **m, horizon_s=240.0)
    ms = max_sensitivity(kp=g.kp, ki=g.ki, kd=g.kd, **m)
    assert overshoot_pct(y) <= 8.0 + 0.05
    assert ms <= 1.6 + 0.01
    s = simc_pi(m["k"], m["tau"], m["theta"] + m["tau2"], 20.0).gains
    ys = step_response(kp=s.kp, ki=s.ki, kd=s.kd, **m, horizon_s=240.0)
    assert np.sum(np.abs(100 - y)) < 0.7 * np.sum(np.abs(100 - ys))
    with pytest.raises(ValueError, match="K > 0"):
        model_optimum(k=-1.0, tau=300.0, theta=5.0)


# The best PID of the paper's rig, noise-free (% OS <= 8): a careful direct search on the
# batched simulator (python -m bench.oracle: a 14^3 grid and six refinements, 8,918
# evaluations) gives IAE 18.30 at (7.26, 0.0169, 33.6).
CAREFUL_BEST_IAE = 18.30


def test_the_oracle_finds_the_best_pid_of_the_papers_rig() -> None:
    """From the rig's step test, within 3 % of the careful search in the oracle's 80
    evaluations, at a kd beyond the old bound of 20 s."""
    tank = Tank(noise_cm=0.0)
    m = batch.step_test([tank])[0]
    starts = starts_from_models(m.fopdt, m.sopdt, out_pct=tank.operating_out_pct)
    o = Oracle(budget=80, starts=starts)

    def on_rig(g: Tuning) -> tuple[float, float]:
        e = batch.evaluate([tank], [g])[0]
        return e.iae, e.os_pct

    best = run(o, on_rig).best
    assert best.feasible
    assert CAREFUL_BEST_IAE * 0.99 < best.iae <= CAREFUL_BEST_IAE * 1.03
    assert best.gains.kd > 20.0
