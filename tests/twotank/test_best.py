"""The robust best PID on the paper's rig (batched, noise-free): it meets every constraint of
the robust merit, and it is what the nominal best is not, robust."""

from __future__ import annotations

import pytest

from loopmath.robust import CONDITIONS, MAX_OS_PCT, RobustScore
from twotank import batch, best, family
from twotank.tank import Tank


def test_the_robust_best_meets_the_constraints_the_nominal_best_breaks() -> None:
    rig = best.quiet(Tank())
    models = batch.step_test([rig])
    search = best.robust_oracles(
        [rig], models, 260, reference_tc_s=[20.0], screen=32, restarts=1
    )
    (robust,), (limit,) = search.oracles, search.load_limits
    (nominal,) = best.oracles([rig], models, 80)
    r, n = robust.best.gains, nominal.best.gains
    sr, sn, ss = best.robust_scores(
        [(0, r), (0, n), (0, best.reference_gains(models, [20.0])[0])], [rig], [limit]
    )
    assert robust.best.feasible and sr.feasible and sr.merit == pytest.approx(robust.best.iae)
    # the nominal best: faster nominally, but its valve-50 % IAE several times its nominal,
    # its load IAE worse than SIMC Tc = 20's
    assert sn.outcomes["nominal"].iae < sr.outcomes["nominal"].iae
    assert sn.outcomes["valve50"].iae > 3 * sn.outcomes["nominal"].iae
    assert sn.load_ratio > 1.1 and not sn.feasible
    # the robust best: better than both on the robust merit, never worse than SIMC's load
    assert sr.merit < 0.8 * sn.merit and sr.merit < 0.8 * ss.merit
    assert sr.load_iae <= ss.load_iae * (1 + 1e-9)
    assert sr.outcomes["valve50"].iae < 2 * sr.outcomes["nominal"].iae
    assert r.kp / r.ki < n.kp / n.ki / 2  # the integral time that the slow mode lacked


def test_the_capped_robust_best_is_no_worse_than_simc_under_any_condition() -> None:
    # held-out 12: the robust best without the caps loses to SIMC Tc = 20 with the valve at
    # 50 % (68.3 against 64.5 in bench.robust); with them it must not lose anywhere
    tank = best.quiet(family.heldout()[12])
    models = batch.step_test([tank])
    ref = best.reference_gains(models)[0]
    found = {}
    for caps in (False, True):
        search = best.robust_oracles([tank], models, 200, screen=32, restarts=1, caps=caps)
        found[caps] = search.oracles[0].best
    assert search.iae_limits is not None
    (capped_score,) = search.scores([(0, found[True].gains)], [tank])
    free, capped, simc = best.robust_scores(
        [(0, found[False].gains), (0, found[True].gains), (0, ref)], [tank],
        search.load_limits,
    )
    assert capped_score.feasible and found[True].feasible
    worse = [c for c in CONDITIONS if free.outcomes[c].iae > simc.outcomes[c].iae]
    assert worse, "the caps bind nowhere here: the test shows nothing"
    assert all(capped.outcomes[c].iae <= simc.outcomes[c].iae * (1 + 1e-9) for c in CONDITIONS)
    assert search.iae_limits[0] == pytest.approx({c: simc.outcomes[c].iae for c in CONDITIONS})
    # what the caps cost: a little of the merit, not its point
    assert free.merit <= capped.merit < 1.1 * free.merit


def test_the_margin_search_leaves_room_inside_every_constraint() -> None:
    rig = best.quiet(Tank())
    models = batch.step_test([rig])
    search = best.robust_oracles([rig], models, 200, screen=32, restarts=1)
    edge = search.oracles[0].best
    held = best.robust_margin([rig], models, [edge.gains], 40, os_margin=2.0, iae_margin=0.05)
    inside = held.oracles[0].best
    assert inside.feasible and held.os_tol == -2.0
    assert held.load_limits[0] == pytest.approx(0.95 * search.load_limits[0])
    (e, i) = search.scores([(0, edge.gains), (0, inside.gains)], [rig])
    assert e.feasible and i.feasible
    # the edge's: on a constraint (within the margin of one); the target's: the margin clear
    def room(sc: RobustScore) -> float:
        assert search.iae_limits is not None
        os_room = min(MAX_OS_PCT[c] - sc.outcomes[c].os_pct for c in CONDITIONS)
        iae_room = min([1 - sc.load_ratio] + [1 - sc.outcomes[c].iae / search.iae_limits[0][c]
                                              for c in CONDITIONS])  # fmt: skip
        return min(os_room / 2.0, iae_room / 0.05)

    assert room(e) < 1.0 <= room(i) + 1e-9
    assert e.merit <= i.merit < 1.1 * e.merit
