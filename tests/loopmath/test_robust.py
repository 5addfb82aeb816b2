"""The robust merit's arithmetic, the AMIGO rule against its closed form, and the oracle's
restarts: a second basin the first search cannot see is found from the next start."""

from __future__ import annotations

import math

import pytest

from hc900 import Tuning
from loopmath import robust
from loopmath.model import LoopModel
from loopmath.oracle import Oracle, box_starts
from loopmath.robust import CONDITIONS, MAX_OS_PCT, Outcome, RobustScore
from loopmath.tuning_rules import amigo_pid


def _score(iaes: tuple[float, float, float], oss: tuple[float, float, float], load: float,
           limit: float = 100.0) -> RobustScore:  # fmt: skip
    return RobustScore({c: Outcome(i, o) for c, i, o in zip(CONDITIONS, iaes, oss, strict=True)},
                       load, limit)  # fmt: skip


def test_the_merit_is_the_mean_iae_and_a_tuning_within_every_limit_is_feasible() -> None:
    s = _score((18.0, 60.0, 27.0), (4.0, 14.0, 16.0), 99.0)
    assert s.merit == pytest.approx(35.0)
    assert s.feasible and s.excess == 0.0 and s.worst_os_pct == 16.0
    assert MAX_OS_PCT == {"nominal": 10.0, "valve50": 20.0, "flowkp50": 20.0}


def test_the_excess_adds_each_overshoot_over_its_limit_and_the_loads_percent_over() -> None:
    # 2 % over nominally, 5 % under the valve, the load 30 % worse than the reference's
    s = _score((18.0, 60.0, 27.0), (12.0, 25.0, 20.0), 130.0)
    assert s.excess == pytest.approx(2.0 + 5.0 + 30.0)
    assert not s.feasible and s.load_ratio == pytest.approx(1.3)


def test_a_diverged_condition_ranks_last_and_a_missing_one_is_refused() -> None:
    s = _score((18.0, math.nan, 27.0), (4.0, math.inf, 16.0), 50.0)
    assert s.merit > 1e8 and not s.feasible
    with pytest.raises(ValueError, match="missing"):
        RobustScore({"nominal": Outcome(1.0, 0.0)}, 1.0)


def test_amigo_is_its_closed_form_on_the_papers_model() -> None:
    k, tau, theta = 3.44, 301.19, 9.21
    g = amigo_pid(k, tau, theta)
    kp = (0.2 + 0.45 * tau / theta) / k
    ti = theta * (0.4 * theta + 0.8 * tau) / (theta + 0.1 * tau)
    td = 0.5 * theta * tau / (0.3 * theta + tau)
    assert (g.kp, g.ki, g.kd) == pytest.approx((kp, kp / ti, kp * td))
    assert g.kp == pytest.approx(4.34, abs=0.01) and kp / g.ki == pytest.approx(57.2, abs=0.1)
    with pytest.raises(ValueError, match="theta > 0"):
        amigo_pid(k, tau, 0.0)


WIDE = Tuning(kp=2.0, ki=0.01, kd=0.0)  # the wide basin's floor: IAE 30
NARROW = Tuning(kp=8.0, ki=0.08, kd=40.0)  # the narrow one's: IAE 25


def two_basins(g: Tuning) -> tuple[float, float]:
    def d2(c: Tuning) -> float:
        return (math.log(g.kp / c.kp) ** 2 + math.log(g.ki / c.ki) ** 2
                + math.log((g.kd + 1) / (c.kd + 1)) ** 2)  # fmt: skip

    return min(30.0 + 4 * d2(WIDE), 25.0 + 40 * d2(NARROW)), 0.0


def _run(o: Oracle) -> Oracle:
    while not o.done:
        g = o.ask()
        o.tell(g, *two_basins(g))
    return o


def test_a_restart_from_the_next_start_finds_the_basin_the_first_search_missed() -> None:
    near_wide = Tuning(kp=2.5, ki=0.012, kd=0.5)  # the better start: in the wide basin
    near_narrow = Tuning(kp=6.0, ki=0.05, kd=25.0)
    assert two_basins(near_wide)[0] < two_basins(near_narrow)[0]
    once = _run(Oracle(budget=300, starts=[near_wide, near_narrow]))
    again = _run(Oracle(budget=300, starts=[near_wide, near_narrow], restarts=1))
    assert once.best.iae == pytest.approx(30.0, abs=0.05)
    assert again.best.iae == pytest.approx(25.0, abs=0.05)
    assert len(again.trials) < 300  # both searches converged within the budget


def test_the_excess_told_decides_feasibility() -> None:
    o = Oracle(budget=2, starts=[WIDE, NARROW])
    a = o.tell(o.ask(), 30.0, 50.0, excess=0.0)  # overshoot over max_os, but told feasible
    b = o.tell(o.ask(), 25.0, 0.0, excess=3.0)
    assert a.feasible and not b.feasible and b.score == pytest.approx(25.0 + 20.0 * 3.0)
    assert o.best is a


def test_the_box_starts_are_spread_around_the_reference_and_seeded() -> None:
    ref = Tuning(kp=2.9, ki=0.024, kd=0.0)
    pts = box_starts(ref, 10.0, 64, seed=3)
    assert pts == box_starts(ref, 10.0, 64, seed=3) and len(pts) == 64
    assert all(ref.kp / 4 <= g.kp <= ref.kp * 8 and ref.ki / 4 <= g.ki <= ref.ki * 4 for g in pts)
    assert max(g.kd for g in pts) > ref.kp * 10.0 and min(g.kd for g in pts) < 1.0
    assert box_starts(ref, 10.0, 0) == []


def test_the_reference_meets_its_own_load_limit_to_the_last_bits() -> None:
    s = _score((18.0, 60.0, 27.0), (4.0, 14.0, 16.0), 891.7606703982137, 891.760670398213)
    assert s.feasible
    assert not _score((18.0, 60.0, 27.0), (4.0, 14.0, 16.0), 892.0, 891.76).feasible


RIG = LoopModel(k=3.460, tau=304.2, tau2=5.78, theta=4.70)  # the rig's step test, second-lag fit


def test_the_model_conditions_change_the_model_as_the_rig_changes() -> None:
    m, out = robust.MODEL_CONDITIONS["valve50"].apply(RIG, 35.0)
    assert (m.k, m.tau, m.tau2, m.theta, out) == pytest.approx((6.92, 608.4, 5.78, 4.70, 17.5))
    m, out = robust.MODEL_CONDITIONS["flowkp50"].apply(RIG, 35.0)
    assert (m.k, m.tau, m.tau2, m.theta, out) == pytest.approx((3.46, 304.2, 13.78, 4.70, 35.0))
    assert robust.MODEL_CONDITIONS["nominal"].apply(RIG, 35.0) == (RIG, 35.0)


def test_a_models_reference_is_simc_on_the_fopdt_its_step_test_fits() -> None:
    # the rig's own reference is SIMC Tc = 20 on its step test's FOPDT: (2.909, 0.02385)
    ref = robust.model_reference(RIG)
    assert ref.kp == pytest.approx(2.909, rel=0.01) and ref.ki == pytest.approx(0.02385, rel=0.02)
    assert ref.kd == 0.0
    fit = robust.model_step_fopdt(RIG)
    assert (fit.k, fit.tau) == pytest.approx((RIG.k, RIG.tau), rel=0.01)
    assert fit.theta > RIG.theta + RIG.tau2 / 2.0  # the step's fit lumps more lag into delay
    # the half rule's FOPDT asks 22 % more ki of the load than the rig's reference gives
    half = robust.reference_pi(robust.half_rule(RIG))
    assert half.ki > 1.2 * 0.02385


def test_each_conditions_iae_may_be_capped_as_the_load_is() -> None:
    caps = {"nominal": 40.0, "valve50": 50.0, "flowkp50": 60.0}
    out = {"nominal": Outcome(40.0, 5.0), "valve50": Outcome(52.5, 5.0), "flowkp50": Outcome(30.0, 5.0)}
    capped = RobustScore(out, 100.0, 200.0, iae_limits=caps)
    assert capped.excess == pytest.approx(5.0) and not capped.feasible  # valve 50 %: 5 % over
    assert RobustScore(out, 100.0, 200.0).feasible  # without caps the same outcomes pass
    # on a model, the reference meets its own caps and its own load limit, to the last bits
    load, model_caps = robust.model_caps(RIG, 35.0)
    ref = robust.model_reference(RIG)
    assert robust.model_score(ref, RIG, 35.0, load, os_tol=100.0, iae_limits=model_caps).feasible
    slow = Tuning(kp=ref.kp / 2.0, ki=ref.ki, kd=0.0)
    assert robust.model_score(slow, RIG, 35.0, load, os_tol=100.0, iae_limits=model_caps).excess > 5.0


def test_a_reference_is_found_whichever_of_the_two_lags_is_the_longer() -> None:
    # one episode can identify a short first lag and a long second one: the step's record
    # covers both (it covered 1.5 x the first alone, and the fit refused a 144 s record)
    long_second = LoopModel(k=2.0, tau=96.0, tau2=1000.0, theta=3.0)
    long_first = LoopModel(k=2.0, tau=1000.0, tau2=96.0, theta=3.0)
    a, b = robust.model_reference(long_second), robust.model_reference(long_first)
    assert a.pid == pytest.approx(b.pid, rel=1e-6)
    assert 0.0 < a.ki < a.kp and math.isfinite(robust.model_load_iae(a, long_second, 30.0))


def test_on_a_model_the_reference_meets_its_load_limit_and_half_its_ki_does_not() -> None:
    ref = robust.model_reference(RIG)
    limit = robust.model_load_iae(ref, RIG, 35.0)
    assert robust.model_score(ref, RIG, 35.0, limit).load_ratio == pytest.approx(1.0)
    slow = Tuning(kp=ref.kp, ki=ref.ki / 2.0, kd=0.0)
    score = robust.model_score(slow, RIG, 35.0, limit)
    assert score.load_ratio == pytest.approx(2.0, rel=0.1)  # the load's IAE is about 1 / ki
    assert not score.feasible and score.excess >= 90.0
    # the model's overshoot limits sit MODEL_OS_MARGIN under the rig's
    assert score.os_tol == -robust.MODEL_OS_MARGIN
