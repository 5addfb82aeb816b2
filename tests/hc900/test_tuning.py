from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hc900 import HC900Tuning, Tuning, paper_start


@pytest.mark.parametrize("kp", [4.0, 2.0])
def test_paper_start_tuning_is_one_repeat_per_minute(kp: float) -> None:
    g = paper_start(kp)
    assert (g.kp, g.ki, g.kd) == pytest.approx((kp, kp / 60, 0.01 * kp))
    hc = g.to_hc900()
    assert hc.gain == kp
    assert hc.reset == pytest.approx(1.0)  # ki = kp/60 1/s
    assert hc.rate == pytest.approx(0.01 / 60)  # kd = 0.01 kp s is a rate of 0.01 s


def test_simc_tc20_gains_in_hc900_units() -> None:
    # SIMC Tc = 20 on the paper's model: Kc = 2.997, tau_I = 116.8 s
    hc = Tuning(kp=2.997, ki=2.997 / 116.8, kd=0.0).to_hc900()
    assert hc.reset == pytest.approx(60 / 116.8)
    assert Tuning.from_hc900(hc).ki == pytest.approx(0.02566, abs=1e-5)


def test_flow_loop_as_found() -> None:
    hc = Tuning(kp=0.2, ki=0.2 / 3, kd=0.67 * 0.2).to_hc900()
    assert (hc.gain, hc.reset, hc.rate) == pytest.approx((0.2, 20.0, 0.67 / 60))


def test_from_hc900_by_the_manual_formulas() -> None:
    g = Tuning.from_hc900(HC900Tuning(gain=2.0, reset=3.0, rate=0.5))
    assert (g.kp, g.ki, g.kd) == pytest.approx((2.0, 2.0 * 3.0 / 60, 2.0 * 0.5 * 60))


pos = st.floats(min_value=1e-3, max_value=1e3)


@given(pos, st.floats(min_value=0, max_value=10), st.floats(min_value=0, max_value=100))
def test_round_trip(kp: float, ki: float, kd: float) -> None:
    g = Tuning.from_hc900(Tuning(kp=kp, ki=ki, kd=kd).to_hc900())
    assert (g.kp, g.ki, g.kd) == pytest.approx((kp, ki, kd), rel=1e-12, abs=1e-15)


def test_a_tuning_is_whole_and_checked_wherever_it_is_made() -> None:
    from pydantic import ValidationError

    from hc900 import KTAU, TF

    g = Tuning(kp=4.0, ki=0.05, kd=1.0)
    assert (g.ktau, g.tf) == (KTAU, TF) == (0.1, 0.1)  # the soft-PLC's defaults
    h = g.replace(ktau=0.3)
    assert h.pid == g.pid and h.ktau == 0.3 and h.tf == TF
    back = Tuning.from_hc900(h.to_hc900(), ktau=h.ktau, tf=h.tf)
    assert back.pid == pytest.approx(h.pid) and (back.ktau, back.tf) == (0.3, TF)
    assert g.scaled((2.0, 0.5, 1.0)).pid == pytest.approx((8.0, 0.025, 1.0))
    assert tuple(g.law()) == (4.0, 0.05, 1.0, KTAU, TF)
    for bad in ({"kp": 0.0}, {"ki": -1e-3}, {"ktau": 1.5}, {"tf": -0.1}):
        field = next(iter(bad))
        with pytest.raises(ValidationError, match=field):
            g.replace(**bad)
    with pytest.raises(ValidationError, match="extra"):
        Tuning(kp=1.0, ki=0.0, kd=0.0, gain=2.0)  # type: ignore[call-arg]


def test_loop_tags_name_a_loops_tuning_once() -> None:
    from hc900 import LEVEL, LoopTags, builtin_map

    assert LoopTags.named("loop2") == LoopTags(2)
    assert LEVEL.n == 1
    assert LEVEL.tuning == ("loop1.gain", "loop1.reset", "loop1.rate")
    assert LEVEL["out_hi"] == "loop1.out_hi"
    assert all(t in builtin_map() for t in (*LEVEL.tuning, *LEVEL.safe_tuning))
    hc = HC900Tuning(gain=2.0, reset=0.5, rate=0.1)
    assert LEVEL.read_tuning(LEVEL.tuning_values(hc)) == hc
    with pytest.raises(ValueError, match="not a loop"):
        LoopTags.named("plant")
