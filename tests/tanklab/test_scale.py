"""The environments' action and observation scales (tanklab.envs.scale), pure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tanklab.envs.scale import KD_FLOOR, KI_FLOOR, GainScale, squash, unsquash

SCALE = GainScale.of((0.05, 100.0), (0.0, 1.0), (0.0, 300.0))


def test_minus_one_is_the_lower_bound_one_the_upper_zero_their_geometric_mean() -> None:
    assert SCALE.gains([-1, -1, -1]) == pytest.approx((0.05, KI_FLOOR, KD_FLOOR))
    assert SCALE.gains([1, 1, 1]) == pytest.approx((100.0, 1.0, 300.0))
    assert SCALE.gains([0, 0, 0]) == pytest.approx(
        (math.sqrt(0.05 * 100), math.sqrt(KI_FLOOR), math.sqrt(KD_FLOOR * 300))
    )
    assert SCALE.gains([7, -9, 0]) == SCALE.gains([1, -1, 0])  # outside [-1, 1]: clipped


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_an_action_reads_back_from_its_gains(a: list[float]) -> None:
    kp, ki, kd = SCALE.gains(a)
    assert SCALE.action(kp, ki, kd) == pytest.approx(np.array(a, dtype=np.float32), abs=1e-5)


def test_gains_outside_the_bounds_are_the_nearest_action() -> None:
    assert SCALE.action(500.0, 0.0, 0.0).tolist() == [1.0, -1.0, -1.0]


@pytest.mark.parametrize(
    ("kp", "ki", "kd", "field"),
    [((0.0, 1.0), (0.0, 1.0), (0.0, 1.0), "bounds.kp"), ((1.0, 2.0), (0.5, 0.1), (0.0, 1.0), "bounds.ki"),
     ((1.0, 2.0), (0.0, 1.0), (0.0, math.inf), "bounds.kd")],
)  # fmt: skip
def test_a_range_that_cannot_be_scaled_is_refused_naming_it(
    kp: tuple[float, float], ki: tuple[float, float], kd: tuple[float, float], field: str
) -> None:
    with pytest.raises(ValueError, match=field):
        GainScale.of(kp, ki, kd)


def test_metrics_squash_onto_zero_one_and_read_back() -> None:
    z = squash([0.0, 1.0, 150.0, 1e4, 1e9, -3.0])
    assert z[0] == 0.0 and z[-1] == 0.0 and z[-2] == 1.0  # negative: 0; past the cap: 1
    assert 0 < z[1] < z[2] < z[3] < 1
    assert unsquash(z[2]) == pytest.approx(150.0)
