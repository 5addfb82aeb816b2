"""hmi-client test sensitivity against a soft-PLC: the live |S(jw)| beside the rig's own
frequency response computed in process (plc_emulator.frequency), and its safety stops."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hc900 import Tuning
from hmi_client import data
from hmi_client.analysis.model_file import write_models
from hmi_client.cli import main
from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient
from loopmath.fopdt import StepFit
from loopmath.sensitivity import controller_response
from plc_emulator.frequency import process_response

ROBUST_BEST = Tuning(kp=8.223, ki=0.07581, kd=49.39)  # bench.robust_rig's, kd large


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    assert main([*argv, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def read(port: int, *tags: str) -> dict[str, float]:
    async def go() -> dict[str, float]:
        async with TagClient(PlcConnection(port=port)) as c:
            return await c.read(*tags)

    return asyncio.run(go())


def write_gains(port: int, g: Tuning) -> None:
    async def go() -> None:
        async with TagClient(PlcConnection(port=port)) as c:
            await c.write_tuning(g)

    asyncio.run(go())


def test_the_live_s_is_the_rigs_in_process_to_5_percent(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = plc_process("--speed", "max", "--start-held", "--noise-cm", "0")
    port = ["--port", str(plc.port)]
    write_gains(plc.port, ROBUST_BEST)
    ws = "0.02,0.035,0.05,0.07,0.1,0.15"
    r = run_json(capsys, "test", "sensitivity", "--w", ws, "--amp", "0.5",
                 "--out", str(tmp_path / "s"), *port)  # fmt: skip
    g = r["gains"]
    assert g["kp"] == pytest.approx(ROBUST_BEST.kp, rel=1e-5)
    assert len(r["points"]) == 6
    want = []
    for pt in r["points"]:
        p = process_response(pt["w"], 0.5)
        c = controller_response(np.array([pt["w"]]), kp=g["kp"], ki=g["ki"], kd=g["kd"],
                                tf=r["tf"], dt=r["dt"])[0]  # fmt: skip
        want.append(abs(1.0 / (1.0 + c * p)))
        assert pt["s_abs"] == pytest.approx(want[-1], rel=0.05), pt
        assert 0.1 < pt["out_amp"] < 1.5  # about the 0.5 % asked for, times |S|
    assert r["ms"] == pytest.approx(max(want), rel=0.05) and r["ms"] == max(
        pt["s_abs"] for pt in r["points"])
    # the loop was left as found: in automatic, at its setpoint, on its gains
    v = read(plc.port, "loop1.auto", "loop1.wsp")
    assert v["loop1.auto"] == 1 and v["loop1.wsp"] == pytest.approx(r["setpoint"])
    rows = [x for x in data.read_rows(tmp_path / "s") if x.episode > 0]
    assert {x.auto for x in rows} == {1} and len({x.episode for x in rows}) == 6


def test_around_the_models_peak_and_the_safety_stops(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = plc_process("--speed", "max", "--start-held")  # with the level's noise
    port = ["--port", str(plc.port)]
    model = tmp_path / "model.json"
    write_models(model, StepFit(k=3.44, tau=301.2, theta=10.1, rms=0.0, r2=1.0), StepFit(k=3.43, tau=301.5, tau2=4.3, theta=5.9, rms=0.0, r2=1.0, second_lag=True))
    r = run_json(capsys, "test", "sensitivity", "--from", str(model), "--out",
                 str(tmp_path / "m"), *port)  # fmt: skip
    ws = [pt["w"] for pt in r["points"]]
    assert len(ws) == 8 and ws == sorted(ws)
    assert ws[0] < r["ms_w"] < ws[-1] or r["ms_w"] in ws[1:-1]  # the peak inside the grid
    for pt in r["points"]:
        assert pt["s_abs"] == pytest.approx(pt["model_s_abs"], rel=0.15)
        assert pt["s_abs_se"] < 0.05  # the noise's share, over four periods
    sp = read(plc.port, "loop1.wsp")["loop1.wsp"]
    # the PV leaves a band set too narrow: stopped, the setpoint restored, exit 1
    assert main(["test", "sensitivity", "--w", "0.05", "--band", "0.05", "--out",
                 str(tmp_path / "band"), *port]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert "the PV left the band" in err and f"the setpoint is back at {sp:g}" in err
    v = read(plc.port, "loop1.auto", "loop1.wsp")
    assert v["loop1.auto"] == 1 and v["loop1.wsp"] == pytest.approx(sp)
    # bad flags: refused by name, nothing recorded
    for bad, name in ((["--amp", "0"], "--amp"), (["--band", "-1"], "--band"),
                      (["--points", "1", "--from", str(model)], "--points")):  # fmt: skip
        argv = ["test", "sensitivity", *bad, "--out", str(tmp_path / "bad"), *port]
        if "--from" not in bad:
            argv += ["--w", "0.05"]
        assert main(argv) == 2
        assert name in capsys.readouterr().err
    assert main(["test", "sensitivity", "--w", "0.05,9", "--out", str(tmp_path / "bad"),
                 *port]) == 2  # fmt: skip
    assert "Nyquist" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
