"""hmi-client step-test, tune, evaluate and metrics against a soft-PLC at max speed."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from hmi_client.cli import main


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    assert main([*argv, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_step_test_then_simc(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = plc_process("--speed", "max")
    m = run_json(
        capsys, "step-test", "--out", str(tmp_path), "--hold-s", "1200", "--port", str(plc.port)
    )
    assert m["K"] == pytest.approx(3.44, rel=0.1)
    assert m["tau"] == pytest.approx(301.19, rel=0.1)
    assert m["theta"] == pytest.approx(9.21, rel=0.15)
    fig = Path(m["figure"])  # the fit-quality figure beside the model
    assert fig == Path(m["model_file"]).with_suffix(".png")
    assert fig.read_bytes()[:4] == b"\x89PNG" and fig.stat().st_size > 10_000
    s = run_json(capsys, "tune", "simc", "--tc", "20", "--tc", "9.21", "--from", m["model_file"])
    assert [r["tc"] for r in s["simc"]] == [20.0, 9.21]
    assert s["simc"][0]["kp"] == pytest.approx(2.997, rel=0.12)
    assert main(["tune", "simc", "--tc", "20", "--model", "3.44,301.19,9.21"]) == 0
    assert "2.997" in capsys.readouterr().out


def test_evaluate_and_metrics(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = plc_process("--speed", "max")
    r = run_json(
        capsys,
        "evaluate",
        "--gains",
        "2.997,0.02566,0",
        "--out",
        str(tmp_path / "ev"),
        "--port",
        str(plc.port),
    )
    assert len(r["steps"]) == 4 and r["average"]["os_pct"] < 15
    again = run_json(capsys, "metrics", str(tmp_path / "ev"))
    assert again["average"] == pytest.approx(r["average"])
    assert (
        main(["evaluate", "--gains", "1,2", "--out", str(tmp_path), "--port", str(plc.port)]) == 2
    )
    assert "3 comma-separated" in capsys.readouterr().err
    assert main(["metrics", str(tmp_path / "nope")]) == 2


def test_relay_tune(plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plc = plc_process("--speed", "max")
    r = run_json(
        capsys, "tune", "relay", "--mode", "slow", "--out", str(tmp_path), "--port", str(plc.port)
    )
    assert r["ku"] > 0 and 10 < r["pu_s"] < 200 and r["kd"] == 0.0
