"""``plc-emulator serve --plant``, ``[plc.plant]`` and ``plc-emulator family``."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient
from plc_emulator.cli import main
from twotank import family
from twotank.tank import Tank


def test_family_sample_writes_member_files_that_serve(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["family", "--sample", "4", "--seed", "9", "--out", str(tmp_path)]) == 0
    assert "wrote 4 member files" in capsys.readouterr().out
    files = sorted(tmp_path.glob("tank-*.toml"))
    assert [f.name for f in files] == [f"tank-{i:03d}.toml" for i in range(4)]
    assert [Tank.from_file(f) for f in files] == family.sample(4, seed=9)
    assert "sample --seed 9" in files[0].read_text(encoding="utf-8")


def test_family_heldout_writes_the_split_with_the_papers_rig_first(tmp_path: Path) -> None:
    assert main(["family", "--heldout", "--out", str(tmp_path)]) == 0
    files = sorted(tmp_path.glob("tank-*.toml"))
    assert len(files) == 20
    assert Tank.from_file(files[0]) == Tank()


def test_family_describe_prints_ranges_and_fopdt_spans(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["family", "--describe", "--models", "4", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [r["field"] for r in d["ranges"]] == [r.field for r in family.RANGES]
    f = d["fopdt"]
    assert f["members"] == 24
    # the paper's rig (tau 301 s, theta 9.2 s) lies inside what the family spans
    assert f["tau_s"]["min"] < 301 < f["tau_s"]["max"]
    assert f["theta_s"]["min"] < 12 < f["theta_s"]["max"]
    assert f["theta_s"]["max"] < 60  # the longest dead time is 20 s, the lags 4 s each
    assert main(["family", "--describe", "--models", "2"]) == 0
    text = capsys.readouterr().out
    assert "dead_time_s" in text and "theta, s" in text


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["family"], "one of the arguments"),
        (["family", "--sample", "3"], "--out: give the directory"),
        (["family", "--sample", "0", "--out", "x"], "--sample: need at least 1"),
        (["family", "--describe", "--models", "0"], "--models: need at least 1"),
    ],
)
def test_bad_family_flags_exit_2_naming_them(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("r_tank_cm = 11\nbogus = 1\n", "bad.toml.bogus: Extra inputs are not permitted"),
        ("r_pipe_cm = 9\n", "bad.toml.r_pipe_cm: Input should be less than or equal to 5"),
        ("f_max_lpm = 2\n", "cannot hold the operating level"),
    ],
)
def test_a_bad_plant_file_is_refused_naming_the_field_and_nothing_starts(
    tmp_path: Path, text: str, needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(text, encoding="utf-8")
    assert main(["serve", "--port", "0", "--plant", str(bad)]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert "plc_started" not in err


def test_a_bad_plc_plant_table_names_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "lab.toml"
    cfg.write_text("[plc.plant]\ndead_time_s = 200\n", encoding="utf-8")
    assert main(["serve", "--config", str(cfg)]) == 2
    assert "plc.plant.dead_time_s: Input should be less than or equal to 120" in (
        capsys.readouterr().err
    )


def test_registers_with_a_plant_show_its_spans(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "tank.toml"
    path.write_text(Tank(span_cm=200.0, f_max_lpm=100.0).as_toml(), encoding="utf-8")
    assert main(["registers", "--json", "--plant", str(path)]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["loop1.pv"]["range"] == [0.0, 200.0]
    assert rows["loop2.pv"]["range"] == [0.0, 50.0]


def test_the_served_member_is_the_file_and_the_lab_toml_table(
    tmp_path: Path, plc_process: Any
) -> None:
    """A member served from its file, and the same from ``[plc.plant]``: the tank's own
    operating level, valve and noise, at rest, read over Modbus."""
    t = Tank(span_cm=200.0, level_pct=40.0, valve_pct=80.0, noise_cm=0.0, dead_time_s=5.0)
    path = tmp_path / "tank.toml"
    path.write_text(t.as_toml(), encoding="utf-8")
    cfg = tmp_path / "lab.toml"
    cfg.write_text("[plc.plant]\n" + t.as_toml(), encoding="utf-8")

    async def read(port: int) -> dict[str, float]:
        async with TagClient(PlcConnection(port=port, timeout_s=5.0)) as tags:
            return await tags.read(
                "loop1.pv", "loop1.wsp", "plant.outflow_valve_pct", "plant.noise_cm"
            )

    for args in (["--plant", str(path)], ["--config", str(cfg)]):
        plc = plc_process("--speed", "max", *args)
        v = asyncio.run(asyncio.wait_for(read(plc.port), timeout=30))
        assert v["loop1.pv"] == pytest.approx(80.0, abs=1e-4)
        assert v["loop1.wsp"] == pytest.approx(80.0, abs=1e-4)
        assert v["plant.outflow_valve_pct"] == pytest.approx(80.0)
        assert v["plant.noise_cm"] == 0.0


def test_the_overlay_gives_the_hmi_the_tanks_spans(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``registers --overlay`` is a map file that ``hmi-client --map`` (RegisterMap.with_file)
    reads: the HMI then computes in the same % as the member's PLC."""
    from hc900 import builtin_map

    path = tmp_path / "tank.toml"
    path.write_text(Tank(span_cm=50.0, f_max_lpm=40.0, level_pct=50.0).as_toml(), encoding="utf-8")
    assert main(["registers", "--overlay", "--plant", str(path)]) == 0
    (tmp_path / "map.json").write_text(capsys.readouterr().out, encoding="utf-8")
    m = builtin_map().with_file(tmp_path / "map.json")
    assert m.pv_span("loop1") == (0.0, 50.0)
    assert m.pv_span("loop2") == (0.0, 20.0)
    assert main(["registers", "--overlay"]) == 0  # the paper's rig changes nothing
    assert json.loads(capsys.readouterr().out) == {"replace": False, "tag": []}
