from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hc900 import HC900Tuning, PidGains, from_hc900, paper_start, to_hc900


@pytest.mark.parametrize("kp", [4.0, 2.0])
def test_paper_start_tuning_is_one_repeat_per_minute(kp: float) -> None:
    g = paper_start(kp)
    assert (g.kp, g.ki, g.kd) == pytest.approx((kp, kp / 60, 0.01 * kp))
    hc = to_hc900(g)
    assert hc.gain == kp
    assert hc.reset == pytest.approx(1.0)  # ki = kp/60 1/s
    assert hc.rate == pytest.approx(0.01 / 60)  # kd = 0.01 kp s is a rate of 0.01 s


def test_simc_tc20_gains_in_hc900_units() -> None:
    # SIMC Tc = 20 on the paper's model: Kc = 2.997, tau_I = 116.8 s
    hc = to_hc900(PidGains(kp=2.997, ki=2.997 / 116.8, kd=0.0))
    assert hc.reset == pytest.approx(60 / 116.8)
    assert from_hc900(hc).ki == pytest.approx(0.02566, abs=1e-5)


def test_flow_loop_as_found() -> None:
    hc = to_hc900(PidGains(kp=0.2, ki=0.2 / 3, kd=0.67 * 0.2))
    assert (hc.gain, hc.reset, hc.rate) == pytest.approx((0.2, 20.0, 0.67 / 60))


def test_from_hc900_by_the_manual_formulas() -> None:
    g = from_hc900(HC900Tuning(gain=2.0, reset=3.0, rate=0.5))
    assert (g.kp, g.ki, g.kd) == pytest.approx((2.0, 2.0 * 3.0 / 60, 2.0 * 0.5 * 60))


pos = st.floats(min_value=1e-3, max_value=1e3)


@given(pos, st.floats(min_value=0, max_value=10), st.floats(min_value=0, max_value=100))
def test_round_trip(kp: float, ki: float, kd: float) -> None:
    g = from_hc900(to_hc900(PidGains(kp=kp, ki=ki, kd=kd)))
    assert (g.kp, g.ki, g.kd) == pytest.approx((kp, ki, kd), rel=1e-12, abs=1e-15)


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
