"""The Bayesian search finds a known optimum, honours the overshoot limit and is repeatable."""

from __future__ import annotations

import asyncio
import math

import pytest

from hc900 import Tuning
from loopmath.gain_search import GainSearch, SearchSpace, search

OPT = Tuning(kp=4.0, ki=0.015, kd=0.3)


async def bowl(g: Tuning) -> tuple[float, float]:
    """A closed-form stand-in for the evaluation: IAE 20 at OPT, quadratic in log-gains; %OS
    grows with ki, so that ki > 0.02 breaks an 8 % limit."""
    d = [math.log(g.kp / OPT.kp), math.log(g.ki / OPT.ki), math.log(g.kd / OPT.kd)]
    iae = 20.0 + 10 * d[0] ** 2 + 10 * d[1] ** 2 + 2 * d[2] ** 2
    return iae, 400.0 * g.ki


def test_the_search_finds_the_optimum_of_a_closed_form_problem() -> None:
    gs = asyncio.run(search(bowl, 40, max_os=8.0, seed=0))
    b = gs.best
    assert len(gs.trials) == 40
    assert b.feasible and b.iae < 20.3
    assert b.gains.kp == pytest.approx(OPT.kp, rel=0.15)
    assert b.gains.ki == pytest.approx(OPT.ki, rel=0.15)


def test_the_overshoot_limit_is_a_constraint() -> None:
    # the unconstrained optimum (ki = 0.015, 6 % OS) is infeasible under a 4 % limit (ki <= 0.01)
    b = asyncio.run(search(bowl, 30, max_os=4.0, seed=1)).best
    assert b.feasible and b.os_pct <= 4.0
    assert b.gains.ki == pytest.approx(0.01, rel=0.25)


def test_a_search_is_repeatable_and_tries_its_start_first() -> None:
    start = [Tuning(kp=2.997, ki=0.02566, kd=0.0)]
    a = asyncio.run(search(bowl, 8, seed=3, start=start))
    b = asyncio.run(search(bowl, 8, seed=3, start=start))
    assert [t.gains for t in a.trials] == [t.gains for t in b.trials]
    assert a.trials[0].gains.kp == pytest.approx(2.997)
    assert a.trials[0].gains.kd == SearchSpace().kd[0]  # kd = 0 starts at the space's floor


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="budget"):
        GainSearch(0)
    with pytest.raises(ValueError, match="kp"):
        SearchSpace(kp=(2.0, 1.0))
    # every tuning a search tries is one an HC900 accepts (Reset 0.02..50 repeats/min)
    gs = asyncio.run(search(bowl, 12, seed=4))
    assert all(0.02 <= 60 * t.gains.ki / t.gains.kp <= 50 for t in gs.trials)
    gs = GainSearch(2)
    with pytest.raises(RuntimeError, match="ask"):
        gs.tell(OPT, 1.0, 0.0)
