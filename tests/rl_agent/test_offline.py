"""Tuning from the historian: rl-agent offline's proposals, their rules, and their way to the PLC."""

from __future__ import annotations

import functools
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hc900 import Tuning
from hmi_client import historian, proposal
from hmi_client.cli import main as hmi_main
from loopmath import robust
from rl_agent import offline
from rl_agent.cli import main as agent_main
from rl_agent.config import AgentConfig, GainBounds
from tests.conftest import OPS_GAINS
from twotank import batch, best
from twotank.tank import Tank


def G(kp: float, ki: float, kd: float) -> Tuning:
    return Tuning(kp=kp, ki=ki, kd=kd)


@pytest.fixture(scope="module")
def history(operations_record: Path) -> historian.History:
    return historian.read_recorded(operations_record)


@pytest.fixture(scope="module")
def rig_best() -> float:
    """The paper's rig's best PID (the oracle on the noise-free rig), its evaluation IAE."""
    return _rig_best()


@functools.cache
def _rig_best() -> float:  # once per process (an xdist worker may set a module fixture up twice)
    quiet = best.quiet(Tank())
    return best.oracles([quiet], batch.step_test([quiet]), 60)[0].best.iae


def _evaluate(*gains: dict[str, float]) -> list[float]:
    quiet = best.quiet(Tank())
    return [e.iae for e in batch.evaluate([quiet] * len(gains), [Tuning(**g) for g in gains])]


def _gains(d: dict[str, Any]) -> dict[str, float]:
    return {k: d[k] for k in ("kp", "ki", "kd")}


@functools.cache
def _rig_robust() -> tuple[float, float]:
    """The rig's robust best (the robust oracle on the noise-free rig, the study's reference
    SIMC Tc = 20 s for its load step): its robust merit, and that reference's load IAE."""
    quiet = best.quiet(Tank())
    found, limits, _, _ = best.robust_oracles([quiet], batch.step_test([quiet]), 200, screen=32,
                                        restarts=2, reference_tc_s=[20.0])  # fmt: skip
    return found[0].best.iae, limits[0]


def _robust_on_rig(*gains: dict[str, float]) -> list[Any]:
    quiet = best.quiet(Tank())
    _, limit = _rig_robust()
    return best.robust_scores([(0, Tuning(**g)) for g in gains], [quiet], [limit])


def test_the_model_method_proposes_a_robust_tuning_within_the_rules(
    history: historian.History,
) -> None:
    """The default objective: the proposal, judged on the rig itself (noise-free, under each
    condition and the load step), meets the constraints, is no worse than SIMC Tc = 20 under
    any condition, and is within 15 % of the rig's robust best (1.106 on this record: holding
    each condition to SIMC's costs the rig 5-10 %, docs/design-notes.md); the tuning in force
    (SIMC's, hand-retuned) is not."""
    doc = offline.propose(history, bootstrap=3)
    p = doc["proposed"]
    assert p is not None and doc["reason"] is None and doc["objective"] == "robust"
    assert p["ms"] <= offline.MAX_MS and doc["predicted_change_pct"]["worst"] < 0
    assert p["predicted_robust"]["excess"] == 0.0 < doc["in_force"]["predicted_robust"]["excess"]
    m = doc["model"]
    assert m["k_pct_per_pct"] == pytest.approx(3.41, rel=0.05) and m["r2"] > 0.99
    assert doc["data"]["used_fraction"] > 0.95 and doc["data"]["tunings"] == 2
    proposed, in_force = _robust_on_rig(_gains(p), _gains(doc["in_force"]))
    merit, _ = _rig_robust()
    assert proposed.merit < in_force.merit and not in_force.feasible
    assert proposed.load_ratio < 1.0
    assert proposed.worst_os_pct <= 20.0 + robust.MEASURED_OS_TOL
    assert proposed.outcomes["nominal"].os_pct <= 10.0 + robust.MEASURED_OS_TOL
    assert proposed.merit < 1.15 * merit, (proposed.merit, merit)
    ref = best.reference_gains(batch.step_test([best.quiet(Tank())]))[0]  # SIMC Tc = 20
    simc = _robust_on_rig(_gains(ref.model_dump()))[0]
    assert all(proposed.outcomes[c].iae < simc.outcomes[c].iae for c in robust.CONDITIONS)


def test_the_nominal_objective_proposes_the_nominal_best(
    history: historian.History, rig_best: float
) -> None:
    doc = offline.propose(history, bootstrap=3, objective="nominal")
    p = doc["proposed"]
    assert p is not None and doc["objective"] == "nominal"
    assert p["ms"] <= offline.MAX_MS and doc["predicted_change_pct"]["worst"] < 0
    proposed, in_force = _evaluate(_gains(p), _gains(doc["in_force"]))
    assert proposed < in_force  # on the rig itself, not only on the model
    assert proposed < 1.25 * rig_best, (proposed, rig_best)
    with pytest.raises(offline.ProposalError, match="objective 'fast'"):
        offline.propose(history, objective="fast")  # type: ignore[arg-type]


def test_the_context_and_simc_methods_read_the_same_history(history: historian.History) -> None:
    ctx = offline.propose(history, method="context", bootstrap=0)
    assert ctx["context"]["moves_read"] >= 2 and set(ctx["context"]["spread"]) == {"kp", "ki", "kd"}
    simc = offline.propose(history, method="simc", bootstrap=0)
    for doc in (ctx, simc):
        assert doc["proposed"] is not None or doc["candidates_refused"]
        if doc["proposed"] is not None:
            assert doc["proposed"]["ms"] <= offline.MAX_MS


def test_no_proposal_when_nothing_is_predicted_better(history: historian.History) -> None:
    first = offline.propose(history, bootstrap=0)
    g = first["proposed"]
    again = offline.propose(history, bootstrap=0, in_force=G(g["kp"], g["ki"], g["kd"]))
    assert again["proposed"] is None
    assert "not predicted better than the tuning in force" in again["reason"]


def test_a_proposal_the_rules_would_change_is_not_made(history: historian.History) -> None:
    cfg = AgentConfig(bounds=GainBounds(kp=(0.1, 3.0), ki=(0.0, 0.5), kd=(0.0, 20.0)))
    doc = offline.propose(history, cfg=cfg, bootstrap=0)
    assert doc["proposed"] is None
    assert all("outside the bounds" in r for r in doc["candidates_refused"])
    assert doc["rules"]["bounds"]["kp"] == [0.1, 3.0]


def test_the_command_writes_the_proposal_and_says_why_it_refuses(
    operations_record: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "proposal.json"
    assert agent_main(["offline", "--data", str(operations_record), "--out", str(out),
                       "--bootstrap", "2"]) == 0  # fmt: skip
    said = capsys.readouterr().out
    assert "proposed: kp" in said and "predicted change" in said and f"wrote {out}" in said
    doc = proposal.read(out)
    assert doc["in_force"]["kp"] == pytest.approx(float(history_kp(operations_record)), rel=1e-6)
    # a CSV without its column map, and data with nothing to tune from: exit 2, nothing written
    csv = tmp_path / "x.csv"
    csv.write_text("t,pv\n0,1\n")
    assert agent_main(["offline", "--data", str(csv), "--out", str(tmp_path / "n.json")]) == 2
    assert "--columns" in capsys.readouterr().err
    lines = ["time,pv,sp,out,mode"] + [f"{i},60.0,60.0,35.0,MAN" for i in range(4000)]
    csv.write_text("\n".join(lines) + "\n")
    assert agent_main(["offline", "--data", str(csv), "--out", str(tmp_path / "n.json"), "--columns",
                       "time=time,pv=pv,sp=sp,out=out,mode=mode", "--sample-s", "1",
                       "--time-unit", "s", "--in-force", "3,0.03,0"]) == 2  # fmt: skip
    assert "manual throughout" in capsys.readouterr().err
    assert not (tmp_path / "n.json").exists()
    assert agent_main(["offline", "--data", str(operations_record), "--out", "p.json",
                       "--method", "nope"]) == 2  # fmt: skip


def history_kp(directory: Path) -> float:
    return float(historian.read_recorded(directory).kp[-1])


def _proposal_file(tmp_path: Path, history: historian.History) -> Path:
    path = tmp_path / "proposal.json"
    proposal.write(offline.propose(history, bootstrap=0), path)
    return path


def test_write_from_a_proposal_shows_asks_and_applies(
    start_plc: Any, history: historian.History, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = start_plc()
    path = _proposal_file(tmp_path, history)
    doc = proposal.read(path)
    port = ["--port", str(plc.port)]
    before = plc.value("loop1.gain")
    # no terminal to ask on, and no --yes: refused, nothing sent
    assert hmi_main([*port, "write", "--from", str(path)]) == 2
    assert "give --yes" in capsys.readouterr().err and plc.value("loop1.gain") == before
    assert hmi_main([*port, "--read-only", "write", "--from", str(path), "--yes"]) == 2
    assert "--read-only" in capsys.readouterr().err and plc.value("loop1.gain") == before
    assert hmi_main([*port, "write", "--from", str(path), "--yes"]) == 0
    shown = capsys.readouterr().out
    assert "kp:" in shown and "->" in shown and "predicted change" in shown
    assert plc.value("loop1.gain") == pytest.approx(doc["proposed"]["kp"], rel=1e-6)
    assert plc.value("loop1.reset") == pytest.approx(
        60 * doc["proposed"]["ki"] / doc["proposed"]["kp"], rel=1e-5)  # fmt: skip


def test_write_from_refuses_a_bad_or_empty_proposal(
    start_plc: Any, history: historian.History, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plc = start_plc()
    port = ["--port", str(plc.port)]
    path = _proposal_file(tmp_path, history)
    doc = json.loads(path.read_text())
    for change, needle in (({"format": "x"}, "not a tanklab offline proposal"),
                           ({"proposed": {**doc["proposed"], "kp": -1}}, "proposed.kp"),
                           ({"proposed": None, "reason": "nothing better"}, "nothing better")):  # fmt: skip
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({**doc, **change}))
        assert hmi_main([*port, "write", "--from", str(bad), "--yes"]) == 2
        assert needle in capsys.readouterr().err
    (tmp_path / "torn.json").write_text(path.read_text()[:100])
    assert hmi_main([*port, "write", "--from", str(tmp_path / "torn.json"), "--yes"]) == 2
    assert plc.value("loop1.gain") == 4.0  # the emulator's start: nothing was written


def test_write_from_asks_at_a_terminal(start_plc: Any, history: historian.History, tmp_path: Path) -> None:
    """Answered 'n' at a real terminal (a pty), the gains stay; 'y' writes them."""
    import os
    import pty

    plc = start_plc()
    path = _proposal_file(tmp_path, history)
    for answer, gain in ((b"n\n", 4.0), (b"y\n", proposal.read(path)["proposed"]["kp"])):
        leader, follower = pty.openpty()
        p = subprocess.Popen([sys.executable, "-m", "hmi_client.cli", "--port", str(plc.port), "write",
                              "--from", str(path)], stdin=follower, stdout=follower, stderr=follower)  # fmt: skip
        os.close(follower)
        seen = b""
        while b"[y/N]" not in seen:
            seen += os.read(leader, 1024)
        os.write(leader, answer)
        assert p.wait(timeout=60) == (0 if answer == b"y\n" else 1)
        os.close(leader)
        assert plc.value("loop1.gain") == pytest.approx(gain, rel=1e-6)


def test_minari_export_loads_and_trains_the_same(
    operations_record: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    import minari
    import numpy as np

    from tanklab.cli import main as tanklab_main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    assert tanklab_main(["dataset", "export", str(operations_record), "--minari", "tanklab/ops-v0"]) == 0
    assert "episodes" in capsys.readouterr().out
    ds = minari.load_dataset("tanklab/ops-v0")
    rows = historian.read_recorded(operations_record)
    assert ds.total_steps == len(rows) - ds.total_episodes
    ep = next(ds.iterate_episodes())
    assert ep.observations.shape[1] == 5 and ep.actions.shape[1] == 4
    assert len(ep.observations) == len(ep.actions) + 1 and np.all(ep.rewards <= 0)
    assert ep.actions[0, 0] == pytest.approx(OPS_GAINS[0], rel=1e-5)
    # the project's own offline training reads the same dataset
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert agent_main(["offline", "--minari", "tanklab/ops-v0", "--out", str(a), "--bootstrap", "0"]) == 0
    assert agent_main(["offline", "--data", str(operations_record), "--out", str(b), "--bootstrap", "0"]) == 0
    pa, pb = proposal.read(a)["proposed"], proposal.read(b)["proposed"]
    for k in ("kp", "ki", "kd"):
        assert pa[k] == pytest.approx(pb[k], rel=0.02, abs=0.05)
    # the same name again is refused, and leaves the dataset as it was
    assert tanklab_main(["dataset", "export", str(operations_record), "--minari", "tanklab/ops-v0"]) == 2
    assert minari.load_dataset("tanklab/ops-v0").total_steps == ds.total_steps
    shutil.rmtree(tmp_path / "datasets")


def test_write_from_checks_the_tuning_again_and_refuses_one_edited_beyond_the_rules(
    start_plc: Any, history: historian.History, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's edit: kp and ki times 8 in an editor. Refused (its Ms on the model the file
    carries, computed afresh: infinite, the loop unstable on it), nothing written; an edit within the rules is written, and
    said to be an edit."""
    plc = start_plc()
    port = ["--port", str(plc.port)]
    path = _proposal_file(tmp_path, history)
    doc = json.loads(path.read_text())
    assert not proposal.edited(doc) and proposal.violations(doc) == []
    p = doc["proposed"]
    hot = tmp_path / "hot.json"
    hot.write_text(json.dumps({**doc, "proposed": {**p, "kp": 8 * p["kp"], "ki": 8 * p["ki"]}}))
    assert hmi_main([*port, "write", "--from", str(hot), "--yes"]) == 2
    err = capsys.readouterr().err
    # kp 8 times the model's robust best is past the loop's stability limit on that model
    assert "edited since rl-agent offline wrote it" in err
    assert "unstable on the proposal's model" in err and "(nothing was sent)" in err
    # the Ms stated in the file is not what is checked: an edit of it changes nothing
    lie = {**doc, "proposed": {**p, "kp": 8 * p["kp"], "ki": 8 * p["ki"], "ms": 1.2}}
    hot.write_text(json.dumps(lie))
    assert hmi_main([*port, "write", "--from", str(hot), "--yes"]) == 2
    wide = {**doc, "proposed": {**p, "kd": 1e4}}
    hot.write_text(json.dumps(wide))
    assert hmi_main([*port, "write", "--from", str(hot), "--yes"]) == 2
    assert "proposed.kd" in capsys.readouterr().err and plc.value("loop1.gain") == 4.0
    mild = {**doc, "proposed": {**p, "kp": 0.95 * p["kp"]}}
    hot.write_text(json.dumps(mild))
    assert hmi_main([*port, "write", "--from", str(hot), "--yes"]) == 0
    assert "changed after rl-agent offline wrote it" in capsys.readouterr().out
    assert plc.value("loop1.gain") == pytest.approx(0.95 * p["kp"], rel=1e-6)
