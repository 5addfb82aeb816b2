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
    # held from scan 1: the seeded noise is the same every run (a PLC running freely until the
    # HMI connects has drawn a wall-clock-dependent part of it)
    plc = plc_process("--speed", "max", "--start-held")
    m = run_json(
        capsys, "step-test", "--out", str(tmp_path), "--hold-s", "1200", "--port", str(plc.port)
    )
    assert m["K"] == pytest.approx(3.44, rel=0.1)
    assert m["tau"] == pytest.approx(301.19, rel=0.1)
    # the paper's 9.21 s; this rig's is 10.42 s without noise, 10.1-10.8 s with it (seeds 1-8)
    assert m["theta"] == pytest.approx(9.21, rel=0.2)
    # the second lag takes 5.8 s of that dead time (4.8 s left: bench.rig_ms's fit, noise-free)
    lag = m["second_lag"]
    assert lag["K"] == pytest.approx(m["K"], rel=0.01) and 3.0 < lag["tau2"] < 9.0
    assert lag["theta"] + lag["tau2"] == pytest.approx(m["theta"], abs=1.5)
    assert lag["rms"] <= m["rms"] * 1.001
    assert json.loads(Path(m["model_file"]).read_text())["second_lag"] == lag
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
    # evaluating again into the same directory is refused (its readers would take both runs
    # for one), before anything is sent, and leaves the directory as it was
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "ev").iterdir()}
    gains = ["--gains", "4.5,0.03,0", "--port", str(plc.port)]
    assert main(["evaluate", *gains, "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err
    assert "holds a previous run (process-" in err and "nothing was sent" in err
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "ev").iterdir()} == before
    assert run_json(capsys, "metrics", str(tmp_path / "ev"))["average"] == again["average"]
    r2 = run_json(capsys, "evaluate", *gains, "--out", str(tmp_path / "ev2"))
    assert len(r2["steps"]) == 4 and r2["average"]["iae"] != r["average"]["iae"]


def test_tune_best_and_bo_search_through_the_evaluation(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = plc_process("--speed", "max", "--start-held", "--seed", "0")
    port = ["--port", str(plc.port), "--hold-s", "120"]
    b = run_json(capsys, "tune", "bo", "--budget", "3", "--start", "2.997,0.02566,0",
                 "--out", str(tmp_path / "bo"), *port)  # fmt: skip
    assert b["budget"] == 3 and b["method"] == "bo"
    with open(tmp_path / "bo" / "search.csv", encoding="utf-8") as f:
        rows = f.read().splitlines()
    assert len(rows) == 4 and rows[0].startswith("trial,kp,ki,kd,iae,os_pct")
    assert rows[1].startswith("1,2.997,0.02566,0.001,")  # the start is tried first
    assert (
        json.loads((tmp_path / "bo" / "best.json").read_text(encoding="utf-8"))["best"] == b["best"]
    )
    best = run_json(capsys, "tune", "best", "--budget", "4", "--apply", "--out",
                    str(tmp_path / "best"), *port)  # fmt: skip
    g = best["best"]
    # no --from and no --start: the step test ran first, and its model's optima are the starts
    from hmi_client.analysis.model_file import read_models
    from loopmath.oracle import starts_from_models

    assert (tmp_path / "best" / "step-test" / "model.json").exists()
    assert len(best["starts"]) == len(starts_from_models(
        *read_models(tmp_path / "best" / "step-test" / "model.json")))  # fmt: skip
    import asyncio

    from hmi_client.config import PlcConnection
    from hmi_client.tags import TagClient

    async def read() -> dict[str, float]:
        async with TagClient(PlcConnection(port=plc.port)) as c:
            return await c.read("loop1.gain", "loop1.reset")

    v = asyncio.run(read())  # --apply wrote the best gains to the loop
    assert v["loop1.gain"] == pytest.approx(g["kp"], rel=1e-5)
    assert v["loop1.reset"] == pytest.approx(60 * g["ki"] / g["kp"], rel=1e-4)
    assert main(["tune", "bo", "--budget", "0", "--out", str(tmp_path / "x"), *port]) == 2


def test_relay_tune(plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plc = plc_process("--speed", "max")
    r = run_json(
        capsys, "tune", "relay", "--mode", "slow", "--out", str(tmp_path), "--port", str(plc.port)
    )
    assert r["ku"] > 0 and 10 < r["pu_s"] < 200 and r["kd"] == 0.0


def test_a_step_test_that_cannot_fit_says_so_without_claiming_nothing_was_sent(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """20 s per step is far shorter than the loop's 300 s lag: the test ran on the plant (its
    output steps were written) and the fit refuses; exit 1 and an honest message."""
    plc = plc_process("--speed", "max", "--start-held")
    argv = ["step-test", "--out", str(tmp_path), "--hold-s", "20", "--port", str(plc.port)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "step test:" in err and "too short or too noisy" in err
    assert "nothing was sent" not in err


def test_simc_from_a_bad_model_file_exits_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "model.json"
    f.write_text('{"K": 3.4, "tau": 301}', encoding="utf-8")
    assert main(["tune", "simc", "--tc", "20", "--from", str(f)]) != 0
    assert f"--from {f}: no 'theta' in it" in capsys.readouterr().err


def test_tune_best_starts_from_the_step_test_models_optima(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import asyncio

    from hmi_client.analysis.model_file import read_models, write_models
    from hmi_client.config import PlcConnection
    from hmi_client.tags import TagClient
    from loopmath.fopdt import StepFit
    from loopmath.oracle import starts_from_models

    path = tmp_path / "model.json"
    write_models(path, StepFit(k=3.52, tau=313.0, theta=9.78, rms=0.0, r2=1.0), StepFit(k=3.52, tau=313.0, tau2=4.39, theta=5.47, rms=0.0, r2=1.0, second_lag=True))
    plc = plc_process("--speed", "max", "--start-held", "--seed", "0")
    port = ["--port", str(plc.port), "--hold-s", "120"]

    async def rest() -> float:  # the output's room to move bounds the model's optima
        async with TagClient(PlcConnection(port=plc.port)) as c:
            return (await c.read("loop1.out"))["loop1.out"]

    out = asyncio.run(rest())
    r = run_json(capsys, "tune", "best", "--budget", "3", "--from", str(path),
                 "--out", str(tmp_path / "best"), *port)  # fmt: skip
    want = starts_from_models(*read_models(path), out_pct=out)
    assert want != starts_from_models(*read_models(path))
    assert r["starts"] == [g.pid_dict() for g in want]
    with open(tmp_path / "best" / "search.csv", encoding="utf-8") as f:
        rows = f.read().splitlines()
    assert len(rows) == 4 and rows[0].startswith("trial,kp,ki,kd,iae,os_pct,feasible,phase")
    assert rows[1].startswith(f"1,{want[0].kp},{want[0].ki},{want[0].kd},")
    assert main(["tune", "best", "--from", str(tmp_path / "none.json"),
                 "--out", str(tmp_path / "x"), *port]) == 2  # fmt: skip
    assert "--from" in capsys.readouterr().err



def test_tune_best_robust_judges_each_trial_on_the_three_conditions_and_the_load(
    plc_process: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import asyncio

    from hmi_client import data
    from hmi_client.analysis.model_file import read_models, write_models
    from hmi_client.config import PlcConnection
    from hmi_client.tags import TagClient
    from loopmath.fopdt import StepFit
    from loopmath.oracle import penalised
    from loopmath.robust import reference_pi, robust_starts

    path = tmp_path / "model.json"
    write_models(path, StepFit(k=3.52, tau=313.0, theta=9.78, rms=0.0, r2=1.0), StepFit(k=3.52, tau=313.0, tau2=4.39, theta=5.47, rms=0.0, r2=1.0, second_lag=True))
    plc = plc_process("--speed", "max", "--start-held", "--seed", "0")
    port = ["--port", str(plc.port), "--hold-s", "120"]

    async def rest() -> float:
        async with TagClient(PlcConnection(port=plc.port)) as c:
            return (await c.read("loop1.out"))["loop1.out"]

    out = asyncio.run(rest())
    for bad, field in (("--max-os=5", "--max-os"), ("--screen=-1", "--screen"),
                       ("--load-hold-s=0", "--load-hold-s")):  # fmt: skip
        assert main(["tune", "best", "--robust", bad, "--from", str(path),
                     "--out", str(tmp_path / "bad"), *port]) == 2  # fmt: skip
        assert field in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()  # refused before anything ran
    where = tmp_path / "robust"
    r = run_json(capsys, "tune", "best", "--robust", "--budget", "3", "--screen", "2",
                 "--load-hold-s", "300", "--from", str(path), "--out", str(where),
                 *port)  # fmt: skip
    fopdt, sopdt = read_models(path)
    ref = reference_pi(fopdt)  # SIMC Tc = 20 s
    assert r["reference"] == ref.model_dump()
    want = robust_starts(fopdt, sopdt, ref, out_pct=out, screen=2)
    assert r["starts"] == [g.pid_dict() for g in want] and len(want) >= 6
    # the load limit is the reference's own load step, as recorded: the error summed over it;
    # its evaluation under each condition caps that condition's IAE
    rows = [x for x in data.read_rows(where / "reference" / "load") if x.episode > 0]
    assert len(rows) == 600 and {x.valve_pct for x in rows} == {70.0, 100.0}
    assert r["load_limit"] == pytest.approx(sum(abs(x.sp - x.pv) for x in rows), rel=1e-9)
    own = json.loads((where / "reference" / "score.json").read_text())
    assert own["gains"] == ref.pid_dict() and own["load_limit"] is None
    conds = ("nominal", "valve50", "flowkp50")
    assert r["iae_limits"] == {c: own[f"iae_{c}"] for c in conds}
    scores = [json.loads((where / f"trial-{n:03d}" / "score.json").read_text()) for n in (1, 2, 3)]
    assert [s["gains"] for s in scores] == r["starts"][:3]
    for s in scores:
        iaes = [s[f"iae_{c}"] for c in ("nominal", "valve50", "flowkp50")]
        assert s["merit"] == pytest.approx(sum(iaes) / 3) and s["load_limit"] == r["load_limit"]
        assert {c: s[f"cap_{c}"] for c in conds} == r["iae_limits"]
    # each condition's IAE is that trial's own evaluation under it
    ev = run_json(capsys, "metrics", str(where / "trial-002" / "valve50"))
    assert ev["average"]["iae"] == pytest.approx(scores[1]["iae_valve50"], rel=1e-6)
    # the best: feasible first, then the lower merit (infeasible: the merit plus its penalty)
    best = min(scores, key=lambda s: (s["excess"] > 0, penalised(s["merit"], s["excess"])))
    assert {"gains": {k: r["best"][k] for k in ("kd", "ki", "kp")}, **r["score"]} == best
    assert r["best"]["trial"] == scores.index(best) + 1
