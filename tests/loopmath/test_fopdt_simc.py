from __future__ import annotations

import numpy as np
import pytest

from loopmath.fopdt import FitError, StepData, fit, fit_sopdt
from loopmath.model import response, response2
from loopmath.tuning_rules import simc_pi


def synthetic(
    k: float,
    tau: float,
    theta: float,
    du: float,
    seconds: float = 1500,
    noise: float = 0.0,
    seed: int = 0,
) -> StepData:
    t = np.arange(0.0, seconds, 1.0)
    y = 60.0 + response(t, k, tau, theta, du) + np.random.default_rng(seed).normal(0, noise, len(t))
    return StepData(t, y, du, 60.0)


def test_recovers_a_known_model_from_up_and_down_steps() -> None:
    m = fit(
        [
            synthetic(3.44, 301.19, 9.21, 2.0, noise=0.02),
            synthetic(3.44, 301.19, 9.21, -2.0, noise=0.02, seed=1),
        ]
    )
    assert (m.k, m.tau, m.theta) == pytest.approx((3.44, 301.19, 9.21), rel=0.02)
    assert m.r2 > 0.999 and m.rms < 0.03


@pytest.mark.parametrize(
    ("steps", "message"),
    [
        ([], "no step"),
        ([StepData(np.arange(5.0), np.zeros(5), 1.0, 0.0)], "too few"),
        ([StepData(np.arange(50.0), np.zeros(50), 0.0, 0.0)], "did not move"),
        ([StepData(np.arange(50.0), np.zeros(50), 1.0, 0.0)], "did not respond"),
    ],
)
def test_refuses_data_that_cannot_support_a_fit(steps: list[StepData], message: str) -> None:
    with pytest.raises(FitError, match=message):
        fit(steps)


def test_refuses_a_record_shorter_than_the_time_constant() -> None:
    with pytest.raises(FitError, match="too short"):
        fit([synthetic(3.44, 301.19, 9.21, 2.0, seconds=100)])


def test_refuses_a_fit_whose_error_outweighs_the_response() -> None:
    """A response buried in noise 25 times its size: the fit is noise, not a model; the same
    noise on a response 100 times larger fits."""
    with pytest.raises(FitError, match="too short or too noisy"):
        fit([synthetic(0.01, 5.0, 0.0, 2.0, seconds=300, noise=0.5)])
    assert fit([synthetic(1.0, 5.0, 0.0, 2.0, seconds=300, noise=0.5)]).k == pytest.approx(
        1.0, rel=0.05
    )


def test_refuses_saturated_steps() -> None:
    with pytest.raises(FitError, match="saturated"):
        fit([synthetic(1.0, 50, 2, 30.0)], saturation=(0, 100), u_start=[80.0])


def test_simc_on_the_papers_model() -> None:
    r = simc_pi(3.44, 301.19, 9.21, tc=20)
    assert r.kc == pytest.approx(2.997, abs=1e-3)  # the Kc = 2.997
    assert r.tau_i == pytest.approx(116.84, abs=0.01)  # tau_I = 4 (Tc + theta)
    assert r.gains.ki == pytest.approx(0.02565, abs=1e-5)
    assert r.hc900.reset == pytest.approx(60 / 116.84, rel=1e-4)
    slow = simc_pi(3.44, 301.19, 9.21, tc=100)
    assert slow.tau_i == 301.19  # min(tau, 4 (Tc + theta))
    with pytest.raises(ValueError, match="SIMC needs"):
        simc_pi(0, 1, 1, 1)


def synthetic2(
    k: float, tau: float, tau2: float, theta: float, du: float, noise: float = 0.0, seed: int = 0
) -> StepData:
    t = np.arange(1.0, 1500.0, 1.0)
    y = response2(t, k, tau, tau2, theta, du)
    return StepData(t, 60.0 + y + np.random.default_rng(seed).normal(0, noise, len(t)), du, 60.0)


def test_the_second_lag_model_is_recovered_and_the_fopdt_one_lumps_it_into_the_delay() -> None:
    steps = [synthetic2(3.41, 301.1, 5.77, 4.78, 2.0, noise=0.005),
             synthetic2(3.41, 301.1, 5.77, 4.78, -2.0, noise=0.005, seed=1)]  # fmt: skip
    m = fit_sopdt(steps)
    assert (m.k, m.tau, m.tau2, m.theta) == pytest.approx((3.41, 301.1, 5.77, 4.78), rel=0.05)
    first = fit(steps)
    assert first.theta == pytest.approx(4.78 + 5.77, abs=1.0) and m.rms < first.rms
    assert fit_sopdt(steps, start=first) == m  # a caller's own FOPDT fit, not fitted again
    # a FOPDT process: the second lag comes out near zero, the delay where it is
    plain = fit_sopdt([synthetic(3.44, 301.19, 9.21, 2.0, noise=0.005)])
    assert plain.tau2 < 1.0 and plain.theta == pytest.approx(9.21, abs=1.0)
    assert plain.tau >= plain.tau2 and plain.as_dict()["tau2"] == plain.tau2


def test_the_second_lag_fit_refuses_what_the_fopdt_fit_does() -> None:
    with pytest.raises(FitError, match="too short"):
        fit_sopdt([synthetic(3.44, 301.19, 9.21, 2.0, seconds=100)])
    with pytest.raises(FitError, match="no step"):
        fit_sopdt([])
