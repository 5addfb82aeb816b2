"""``hmi-client run operations``: a day of plant operation, as a schedule and as a record."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import pytest

from hmi_client import data
from hmi_client.cli import main
from hmi_client.experiments import ExperimentError, preset
from hmi_client.experiments.presets import OPS_MOVE_S


def test_the_schedule_is_seeded_and_fills_the_hours() -> None:
    a = preset("operations", hours=8, seed=4, retunes=2)
    b = preset("operations", hours=8, seed=4, retunes=2)
    assert a == b
    assert a != preset("operations", hours=8, seed=5, retunes=2)
    assert sum(p.hold_s for p in a.phases) == pytest.approx(8 * 3600)
    sps = [p.setpoints[0] for p in a.phases]
    assert all(55 <= sp <= 65 for sp in [a.initial_sp, *sps])
    moves = sum(1 for x, y in itertools.pairwise(sps) if x != y)
    assert 8 * 3600 / OPS_MOVE_S[1] - 1 <= moves <= 8 * 3600 / OPS_MOVE_S[0] + 1
    assert sum(p.retune is not None for p in a.phases) == 2
    valve = [p for p in a.phases if p.perturb.valve_factor is not None]
    assert valve and all(0.75 <= p.perturb.valve_factor <= 0.92 for p in valve)  # type: ignore[operator]
    assert not any(p.training for p in a.phases) and not a.supervisor.enabled
    quiet = preset("operations", hours=8, seed=4, disturbances=0)
    assert all(p.perturb.valve_factor is None for p in quiet.phases)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"hours": 0}, "hours"), ({"band": (65.0, 55.0)}, "band"), ({"retunes": -1}, "retunes")],
)
def test_a_bad_schedule_is_refused(kw: dict[str, Any], needle: str) -> None:
    with pytest.raises(ExperimentError, match=needle):
        preset("operations", **kw)


def test_the_record_holds_the_moves_the_valve_and_the_retune(operations_record: Path) -> None:
    events = data.read_events(operations_record)
    kinds = [e["event"] for e in events]
    assert kinds.count("retune") == 1
    retune = next(e for e in events if e["event"] == "retune")
    assert retune["kp_before"] == pytest.approx(2.997, rel=1e-5)
    assert "perturbation" in kinds and "perturbation_undone" in kinds
    start = next(e for e in events if e["event"] == "experiment_start")
    assert start["pv_span"] == [0.0, 100.0]
    rows = data.read_rows(operations_record)
    assert len(rows) >= 3 * 3600  # every level-loop sample of 3 plant hours (and the settling)
    assert {round(r.kp, 3) for r in rows} >= {2.997, round(retune["kp"], 3)}
    assert len({r.sp for r in rows}) >= 3


def test_bad_operation_flags_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "operations", "--out", "x", "--band", "65"]) == 2
    assert "LO,HI" in capsys.readouterr().err
    assert main(["run", "operations", "--out", "x", "--gains", "1,2"]) == 2
    assert "KP,KI,KD" in capsys.readouterr().err
    assert main(["run", "operations", "--out", "x", "--hours", "-1"]) == 2
    assert "--hours" in capsys.readouterr().err


def test_json_summary_counts_the_episodes(operations_record: Path) -> None:
    starts = [e for e in data.read_events(operations_record) if e["event"] == "episode_start"]
    assert len(starts) >= 4
    assert json.dumps(starts[0])  # plain JSON
