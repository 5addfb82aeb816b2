"""The robust best PID on the paper's rig (batched, noise-free): it meets every constraint of
the robust merit, and it is what the nominal best is not, robust."""

from __future__ import annotations

import pytest

from twotank import batch, best
from twotank.tank import Tank


def test_the_robust_best_meets_the_constraints_the_nominal_best_breaks() -> None:
    rig = best.quiet(Tank())
    models = batch.step_test([rig])
    (robust,), (limit,) = best.robust_oracles(
        [rig], models, 260, reference_tc_s=[20.0], screen=32, restarts=1
    )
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
