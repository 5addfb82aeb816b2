"""bench.objective --landscape: the agent's training cost beside the evaluation, per tuning."""

from __future__ import annotations

import re

import pytest
from bench import objective


def test_a_tuning_that_is_not_three_numbers_is_refused_by_name(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        objective.main(["--landscape", "5,0.02"])
    assert exc.value.code == 2
    assert "--landscape: three numbers kp,ki,kd, not '5,0.02'" in capsys.readouterr().err


def test_the_move_penalty_flattens_the_cost_between_a_pi_and_the_best_pid(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The PI kp 5 is about 20 % worse than the best PID on the evaluation and on the cost
    without a move penalty, but within a few % of it on the cost with w = 0.03."""
    argv = ["--best", "6.958,0.018575,20", "--weights", "0.03", "0", "--episodes", "2"]
    assert objective.main([*argv, "--landscape", "5,0.02,0.5"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"\| 6\.958, 0\.018575, 20 \(best\) \| 1\.000 \| 1\.000 \| 1\.000 ", out)
    row = re.search(r"\| 5, 0\.02, 0\.5 \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \(([\d.]+)\) \|", out)
    assert row is not None, out
    w03, w0, iae = (float(row[i]) for i in (1, 2, 3))
    assert 1.0 < w03 < 1.05 and w0 > 1.15 and iae > 1.15
