"""One loop model (loopmath.model.LoopModel): its units, its responses, its old spellings."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from loopmath.fopdt import StepFit
from loopmath.model import LoopModel
from loopmath.robust import reference_pi
from loopmath.sensitivity import loop_response
from loopmath.tuning_rules import simc_pi

RIG_CM = LoopModel(k=3.41, tau=301.1, theta=4.78, tau2=5.77, pv_span=100.0, units="cm")


def test_k_is_in_the_pvs_units_and_k_pct_in_the_pids() -> None:
    tall = RIG_CM.model_copy(update={"k": 6.82, "pv_span": 200.0})  # cm per %, a 200 cm span
    assert tall.k_pct == pytest.approx(3.41) and tall.in_pct().k == pytest.approx(3.41)
    assert tall.in_pct().units == "%" and RIG_CM.in_pct().k == RIG_CM.k
    # the load step's reference on a fit of that tank is the one of its % model
    fit = StepFit(k=6.82, tau=301.1, theta=10.0, pv_span=200.0, units="cm")
    assert reference_pi(fit).pid == pytest.approx(simc_pi(3.41, 301.1, 10.0, 20.0).gains.pid)


def test_its_step_and_frequency_responses() -> None:
    t = np.array([0.0, 4.0, 5.0, 30.0, 300.0, 3000.0])
    y = RIG_CM.step(t, du=2.0)
    assert y[:2].tolist() == [0.0, 0.0]  # within the dead time
    assert y[-1] == pytest.approx(2.0 * 3.41, rel=1e-4) and np.all(np.diff(y) >= 0)
    w = np.array([1e-4, 1e-2, 0.1])
    g = RIG_CM.frequency(w)
    assert abs(g[0]) == pytest.approx(3.41, rel=1e-3)
    want = 3.41 * np.exp(-1j * w * 4.78) / ((301.1j * w + 1) * (5.77j * w + 1))
    assert np.allclose(g, want)
    # the loop functions take it as it is
    lr = loop_response(w, kp=2.0, ki=0.01, kd=0.0, tf=0.1, dt=1.0, **RIG_CM.plant_kwargs())
    assert lr.shape == w.shape


def test_the_old_spellings_load_and_bad_values_are_refused() -> None:
    old = LoopModel.model_validate({"K": 3.44, "tau_s": 301.19, "theta_s": 9.21, "tau2_s": 0.0})
    assert old == LoopModel(k=3.44, tau=301.19, theta=9.21)
    assert old.model_dump(by_alias=True)["K"] == 3.44  # results and model files say K
    for bad, field in (({"tau": 0.0}, "tau"), ({"theta": -1.0}, "theta"), ({"pv_span": 0}, "pv_span")):
        with pytest.raises(ValidationError, match=field):
            LoopModel(**{"k": 1.0, "tau": 10.0, "theta": 1.0, **bad})
