from __future__ import annotations

import numpy as np
import pytest

from loopmath.relay import LimitCycle, RelayError, limit_cycle, relay_tuning


def test_limit_cycle_of_a_sine() -> None:
    t = np.arange(0, 600, 0.5)
    e = 0.8 * np.sin(2 * np.pi * t / 60.0)
    c = limit_cycle(t, e, relay_d=5.0)
    assert c.period_s == pytest.approx(60.0, rel=1e-3)
    assert c.amplitude == pytest.approx(0.8, rel=1e-2)
    assert c.ku == pytest.approx(4 * 5 / (np.pi * 0.8), rel=1e-2)


def test_no_limit_cycle_is_refused() -> None:
    t = np.arange(0, 100, 1.0)
    with pytest.raises(RelayError, match="full cycles"):
        limit_cycle(t, np.exp(-t / 10), relay_d=5)
    growing = np.exp(t / 40) * np.sin(2 * np.pi * t / 10)
    with pytest.raises(RelayError, match="not settled"):
        limit_cycle(t, growing, relay_d=5)


def test_rules() -> None:
    c = LimitCycle(amplitude=4 / np.pi, period_s=40.0, relay_d=1.0, cycles=4)  # Ku = 1
    fast = relay_tuning(c, "fast")
    assert (fast.kp, fast.ki, fast.kd) == pytest.approx((0.6, 0.6 / 20, 0.6 * 5))
    slow = relay_tuning(c, "slow")
    assert (slow.kp, slow.ki, slow.kd) == pytest.approx((1 / 4, 1 / 4 / 160, 0.0))
