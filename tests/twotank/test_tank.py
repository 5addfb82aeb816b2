"""A tank as a user states it: the paper's rig by default, its setpoints, and what is refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from twotank.tank import NOISE_CM, Tank, TankInvalid


def test_the_default_tank_is_the_papers_rig() -> None:
    t = Tank()
    assert (t.span_cm, t.height_cm, t.level_cm, t.flow_span_lpm) == (100.0, 100.0, 60.0, 30.0)
    assert (t.valve_pct, t.noise_cm, t.dead_time_s) == (100.0, NOISE_CM, 0.0)
    assert t.training_setpoints == [65.0, 60.0]
    assert t.evaluation_setpoints == [60.0, 65.0, 60.0, 63.0]
    assert t.level_gain() == pytest.approx(3.44, rel=0.01)  # the paper's FOPDT K
    assert t.operating_out_pct == pytest.approx(35.0, abs=0.5)


def test_setpoints_move_with_the_span_and_the_operating_level() -> None:
    t = Tank(span_cm=200.0, level_pct=40.0)
    assert t.height_cm == 200.0  # the tank is as tall as its transmitter's span
    assert t.level_cm == 80.0
    assert t.training_setpoints == [90.0, 80.0]
    assert t.evaluation_setpoints == [80.0, 90.0, 80.0, 86.0]


@pytest.mark.parametrize(
    ("data", "field", "needle"),
    [
        ({"r_tank": 11.0}, "plant.r_tank", "Extra inputs are not permitted"),
        ({"r_tank_cm": 0.5}, "plant.r_tank_cm", "greater than or equal to 2"),
        ({"dead_time_s": -1}, "plant.dead_time_s", "greater than or equal to 0"),
        ({"valve_pct": 120}, "plant.valve_pct", "less than or equal to 100"),
        ({"span_cm": 100, "height_cm": 50}, "plant", "height_cm (50) is below span_cm (100)"),
        # a 3 L/min pump cannot hold 60 cm with the paper's pipe (10.5 L/min out)
        ({"f_max_lpm": 3.0}, "plant", "f_max_lpm: a 3 L/min pump cannot hold"),
    ],
)
def test_a_tank_that_cannot_be_is_refused_naming_the_field(
    data: dict[str, float], field: str, needle: str
) -> None:
    with pytest.raises(TankInvalid) as err:
        Tank.from_data(data)
    assert err.value.field == field
    assert needle in str(err.value)


def test_a_member_file_reads_back_exactly(tmp_path: Path) -> None:
    t = Tank(r_tank_cm=9.3, dead_time_s=7.25, span_cm=50.0, level_pct=71.0, noise_cm=0.0)
    path = tmp_path / "tank.toml"
    path.write_text(t.as_toml("a test tank\nsecond line"), encoding="utf-8")
    assert path.read_text(encoding="utf-8").startswith("# a test tank\n# second line\n")
    assert Tank.from_file(path) == t
    nested = tmp_path / "nested.toml"
    nested.write_text("[plant]\n" + t.as_toml(), encoding="utf-8")
    assert Tank.from_file(nested) == t


def test_a_bad_member_file_is_refused_naming_the_file_and_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("r_tank_cm = 500\n", encoding="utf-8")
    with pytest.raises(TankInvalid, match=r"bad\.toml\.r_tank_cm: .*less than or equal to 100"):
        Tank.from_file(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("r_tank_cm = = 1\n", encoding="utf-8")
    with pytest.raises(TankInvalid, match="not valid TOML"):
        Tank.from_file(broken)
    with pytest.raises(TankInvalid, match="cannot read"):
        Tank.from_file(tmp_path / "missing.toml")
