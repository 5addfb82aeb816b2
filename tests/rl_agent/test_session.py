"""The training schedule the agent runs with: exactly the episodes asked for, the paper's order."""

from __future__ import annotations

import pytest

from rl_agent.session import training_schedule


def _setpoints(episodes: int, constrained: bool) -> list[float]:
    exp = training_schedule(episodes, constrained=constrained, hold_s=240.0)
    assert exp.wait_for_gains
    return [sp for ph in exp.phases for _ in range(ph.cycles) for sp in ph.setpoints]


@pytest.mark.parametrize("episodes", [1, 2, 3, 15, 16])
def test_unconstrained_alternates_65_and_60(episodes: int) -> None:
    assert _setpoints(episodes, False) == [65.0, 60.0] * (episodes // 2) + [65.0] * (episodes % 2)


def test_constrained_adds_the_60_63_steps_and_keeps_its_output_limit() -> None:
    sps = _setpoints(15, True)
    assert sps == [65.0, 60.0, 63.0, 60.0] * 3 + [65.0, 60.0, 63.0]
    exp = training_schedule(15, constrained=True)
    assert {ph.perturb.level_out_hi for ph in exp.phases} == {50.0}
