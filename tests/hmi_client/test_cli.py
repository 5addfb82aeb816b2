"""hmi-client from the command line, against a real soft-PLC."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hc900 import Tuning
from hmi_client.cli import main
from hmi_client.config import PlcConnection
from hmi_client.sync import SyncTagClient
from tests.conftest import free_port


def test_read_json_and_table(start_plc: Any, capsys: pytest.CaptureFixture[str]) -> None:
    plc = start_plc()
    assert main(["read", "loop1.pv", "loop1.gain", "--json", "--port", str(plc.port)]) == 0
    values = json.loads(capsys.readouterr().out)
    assert values["loop1.gain"] == 4.0 and values["loop1.pv"] == pytest.approx(60, abs=0.1)
    assert main(["--port", str(plc.port), "read", "loop1.pv"]) == 0  # flags before the command too
    assert "cm" in capsys.readouterr().out


def test_write_plain_tags_and_gains(start_plc: Any, capsys: pytest.CaptureFixture[str]) -> None:
    plc = start_plc()
    assert main(["write", "loop1.wsp=62", "loop1.kp=2.5", "--port", str(plc.port)]) == 0
    assert plc.value("loop1.wsp") == 62.0
    assert plc.value("loop1.gain") == 2.5
    assert plc.value("loop1.reset") == pytest.approx(
        60 * (4 / 60) / 2.5, rel=1e-6
    )  # ki kept at 4/60
    assert main(["write", "loop1.ki=0.05", "loop1.kd=0", "--port", str(plc.port)]) == 0
    assert plc.value("loop1.reset") == pytest.approx(60 * 0.05 / 2.5, rel=1e-6)
    assert plc.value("loop1.rate") == 0.0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["write", "loop1.gain=5000"], "outside 0.1..1000"),
        (["write", "loop1.gian=5"], "did you mean"),
        (["write", "loop1.gain"], "not TAG=VALUE"),
        (["write", "loop1.gain=abc"], "not a number"),
        (["write", "loop1.kp=-1"], "must be > 0"),
        (["write", "loop1.pv=3"], "read only"),
        (["read", "nope.tag"], "no tag named"),
        (["read", "loop1.pv", "--port", "70000"], "hmi.port"),
        (["read", "loop1.pv", "--float-format", "XYZ"], "--float-format"),
        (["run", "no-such-preset", "--out", "x"], "no preset"),
        (["record", "--out", "x", "--rate-hz", "0"], "--rate-hz"),
    ],
)
def test_bad_input_exits_2_and_sends_nothing(
    start_plc: Any, argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = start_plc()
    before = plc.value("loop1.gain")
    args = [*argv, "--port", str(plc.port)] if "--port" not in argv else argv
    assert main(args) == 2
    assert needle in capsys.readouterr().err
    assert plc.value("loop1.gain") == before


def test_read_only_mode_refuses_writes(start_plc: Any, capsys: pytest.CaptureFixture[str]) -> None:
    plc = start_plc()
    assert main(["write", "loop1.wsp=61", "--read-only", "--port", str(plc.port)]) == 2
    assert "read-only" in capsys.readouterr().err
    assert plc.value("loop1.wsp") == 60.0


def test_no_plc_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    assert main(["read", "loop1.pv", "--port", str(port), "--timeout", "0.3"]) == 1
    assert f"127.0.0.1:{port}" in capsys.readouterr().err


def test_sync_facade(start_plc: Any) -> None:
    plc = start_plc()
    with SyncTagClient(PlcConnection(port=plc.port)) as c:
        c.write({"loop1.wsp": 61.0})
        hc = c.write_tuning(Tuning(kp=3.0, ki=0.05, kd=0.0))
        v = c.read("loop1.wsp", "loop1.gain")
    assert v == {"loop1.wsp": 61.0, "loop1.gain": 3.0}
    assert hc.reset == pytest.approx(1.0)


def test_run_a_preset_as_a_process(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hmi_client.cli",
            "run",
            "evaluate",
            "--hold-s",
            "30",
            "--out",
            str(tmp_path),
            "--json",
            "--port",
            str(plc.port),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        stdin=subprocess.DEVNULL,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["episodes"] == 4 and summary["lockstep"]
    assert [e["setpoint"] for e in summary["per_episode"]] == [60.0, 65.0, 60.0, 63.0]
    assert Path(summary["data_file"]).exists()
