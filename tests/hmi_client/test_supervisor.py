"""The supervisor, pure: samples in, a reason to fall back (or none) out."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from hmi_client.experiments import Phase, Relay, Supervisor
from hmi_client.experiments.supervisor import EpisodeWatch, Settling
from tests.rows import sample_row


def test_a_level_out_of_range_falls_back_at_once_and_poor_tracking_at_the_end() -> None:
    watch = EpisodeWatch(Supervisor(band_cm=1.0, level_lo_cm=5.0, level_hi_cm=95.0), sp=65.0)
    assert watch.observe(sample_row(pv=64.0)) is None
    assert watch.observe(sample_row(pv=96.0)) == "level 96.00 cm outside 5..95"
    assert watch.at_end(sample_row(pv=64.5)) is None
    assert watch.at_end(sample_row(pv=63.5)) == "|e| = 1.50 cm > 1 cm at the end of the timer"
    off = EpisodeWatch(Supervisor(enabled=False), sp=65.0)
    assert off.observe(sample_row(pv=200.0)) is None and off.at_end(sample_row(pv=0.0)) is None


def test_settled_once_inside_the_band_for_the_hold_time() -> None:
    s = Settling(Supervisor(settle_band_cm=0.25, settle_hold_s=3.0), dt=1.0)
    inside, outside = sample_row(sp=60.0, pv=60.1), sample_row(sp=60.0, pv=60.5)
    assert [s.observe(r) for r in (inside, inside, outside, inside, inside)] == [False] * 5
    assert s.observe(inside)  # three in a row


def test_a_relay_phase_has_one_setpoint() -> None:
    Phase(setpoints=[60.0], relay=Relay(), training=False)
    with pytest.raises(ValidationError, match="one setpoint and one cycle"):
        Phase(setpoints=[60.0, 65.0], relay=Relay(), training=False)


def test_the_limits_left_out_are_fractions_of_the_level_span() -> None:
    """The paper's 1, 5, 95 and 0.25 cm on its 0-100 cm rig; twice those on a 200 cm tank;
    a limit given in cm stays as given."""
    paper = Supervisor().for_span((0.0, 100.0))
    assert (paper.band_cm, paper.level_lo_cm, paper.level_hi_cm, paper.settle_band_cm) == (
        1.0, 5.0, 95.0, 0.25,
    )  # fmt: skip
    big = Supervisor(band_cm=3.0).for_span((0.0, 200.0))
    assert (big.band_cm, big.level_lo_cm, big.level_hi_cm, big.settle_band_cm) == (
        3.0, 10.0, 190.0, 0.5,
    )  # fmt: skip
    # a 160 cm level is inside a 200 cm tank's limits, where a fixed 95 cm tripped at once
    watch = EpisodeWatch(Supervisor().for_span((0.0, 200.0)), sp=160.0)
    assert watch.observe(sample_row(pv=160.0)) is None
    with pytest.raises(ValueError, match="for_span"):
        EpisodeWatch(Supervisor(), sp=60.0)
    with pytest.raises(ValueError, match="for_span"):
        Settling(Supervisor(), dt=1.0)
