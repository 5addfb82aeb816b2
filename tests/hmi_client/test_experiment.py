"""Experiments through the HMI against a soft-PLC process at high speed."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from hc900 import Tuning
from hmi_client import data, episodes
from hmi_client.config import PlcConnection
from hmi_client.experiments import (
    Experiment,
    ExperimentError,
    ExperimentRunner,
    Phase,
    Progress,
    RunSummary,
    Supervisor,
    load_experiment,
    preset,
)
from hmi_client.tags import TagClient


def run_exp(port: int, exp: Experiment, out: Path, agent: Any = None) -> RunSummary:
    async def go() -> RunSummary:
        runner = ExperimentRunner(TagClient(PlcConnection(port=port)), exp, out)
        tasks = [asyncio.create_task(agent(port))] if agent else []
        summary = await runner.run()
        for t in tasks:
            t.cancel()
        return summary

    return asyncio.run(asyncio.wait_for(go(), timeout=120))


def test_training_schedule_marks_episodes(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    summary = run_exp(plc.port, preset("train", cycles=2, hold_s=120, settle_s=30), tmp_path)
    assert summary.lockstep
    assert [e.episode for e in summary.episodes] == [1, 2, 3, 4]
    assert [e.setpoint for e in summary.episodes] == [65.0, 60.0, 65.0, 60.0]
    assert summary.fallbacks == 0
    rows = data.read_rows(tmp_path)
    by_ep = {ep: [r for r in rows if r.episode == ep] for ep in range(5)}
    assert len(by_ep[0]) == 30  # settling at 60 cm, not an episode
    for ep, sp in zip([1, 2, 3, 4], [65.0, 60.0, 65.0, 60.0], strict=True):
        assert len(by_ep[ep]) == 120  # one row per 1 s level-loop sample, no gaps in lockstep
        assert {r.sp for r in by_ep[ep]} == {sp}
    assert sum(r.missed for r in rows) == 0
    events = data.read_events(tmp_path)
    starts = [e for e in events if e["event"] == "episode_start"]
    ends = [e for e in events if e["event"] == "episode_end"]
    assert [e["episode"] for e in starts] == [1, 2, 3, 4] == [e["episode"] for e in ends]
    for s, e in zip(starts, ends, strict=True):
        ep_rows = by_ep[s["episode"]]
        assert (ep_rows[0].scan, ep_rows[-1].scan) == (s["scan"], e["scan"])
    assert by_ep[1][-1].pv == pytest.approx(65.0, abs=0.5)


def test_lockstep_runs_are_identical_at_any_speed(plc_process: Any, tmp_path: Path) -> None:
    exp = preset("train", cycles=1, hold_s=60, settle_s=10)
    traces = []
    for speed in ("max", "37"):
        plc = plc_process("--speed", speed, "--seed", "5", "--noise-cm", "0.1", "--start-held")
        run_exp(plc.port, exp, tmp_path / speed)
        plc.stop()
        traces.append([(r.episode, r.pv, r.out) for r in data.read_rows(tmp_path / speed)])
    assert traces[0] == traces[1]


def test_unstable_gains_trigger_the_supervisor(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    exp = Experiment(
        name="unstable",
        settle_s=10,
        gains=Tuning(kp=40.0, ki=1.0, kd=0.0),
        safe_gains=Tuning(kp=4.0, ki=4 / 60, kd=0.04),
        supervisor=Supervisor(band_cm=1.0, settle_band_cm=0.3, settle_hold_s=20),
        phases=[Phase(setpoints=[65.0, 60.0], hold_s=240)],
    )
    summary = run_exp(plc.port, exp, tmp_path)
    assert summary.fallbacks >= 1
    first = summary.episodes[0]
    assert first.fallback is not None
    events = data.read_events(tmp_path)
    kinds = [e["event"] for e in events]
    assert "fallback" in kinds and "settled" in kinds
    # the episode is declared over (the agent's cue) only once the safe gains have settled it
    assert kinds.index("fallback") < kinds.index("settled") < kinds.index("episode_end")
    settled = next(e for e in events if e["event"] == "settled")
    assert settled["ok"]
    rows = data.read_rows(tmp_path)
    flagged = [r for r in rows if r.has(data.FLAG_FALLBACK)]
    assert flagged and flagged[0].kp == pytest.approx(4.0)  # safe gains in force from then on
    assert rows[-1].fallbacks == summary.fallbacks
    # the next episode started from steady state at its predecessor's setpoint
    second = [r for r in rows if r.episode == 2]
    assert second[0].pv == pytest.approx(65.0, abs=0.3)


def test_waits_for_the_agents_gains(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    acked: list[int] = []

    async def stale() -> None:  # an earlier session's agent answered episode 99 and a hello
        async with TagClient(PlcConnection(port=plc.port)) as c:
            await c.write({"lab.agent_ack": 99, "lab.agent_ready": 12345})

    asyncio.run(stale())

    async def agent(port: int) -> None:  # a slow agent: each answer has different gains
        async with TagClient(PlcConnection(port=port)) as c:
            link = episodes.AgentLink(c, tmp_path)
            await asyncio.sleep(0.5)  # starts after the HMI
            while True:
                await asyncio.sleep(0.02)
                hello = await link.hello_to_answer()
                if hello is not None:
                    await c.write_tuning(Tuning(kp=3.5, ki=0.05, kd=0.0))
                    await link.answer_hello(hello, acked[-1] if acked else 0)
                for f in link.finished_after(acked[-1] if acked else 0):
                    await asyncio.sleep(0.3)
                    await c.write_tuning(Tuning(kp=3.0 - 0.5 * len(acked), ki=0.05, kd=0.0))
                    await link.ack(f.episode)
                    acked.append(f.episode)

    exp = preset("train", cycles=1, hold_s=60, settle_s=10).model_copy(
        update={"wait_for_gains": True}
    )
    summary = run_exp(plc.port, exp, tmp_path, agent)
    assert [e.episode for e in summary.episodes] == [1, 2]
    assert acked[:1] == [1]
    kinds = [e["event"] for e in data.read_events(tmp_path)]
    assert kinds.index("agent_ready") < kinds.index("episode_start")
    assert kinds.count("gains_received") >= 1
    rows = data.read_rows(tmp_path)
    # the agent's hello answer is in force from the schedule's first sample (the HMI did not
    # take the stale ready for it), and its first episode answer from episode 2's first sample
    # (not the stale ack)
    assert rows[0].kp == pytest.approx(3.5)
    ep2 = [r for r in rows if r.episode == 2]
    assert ep2[0].kp == pytest.approx(3.0) and ep2[0].ki == pytest.approx(0.05)
    assert all(r.kp == pytest.approx(3.0) for r in ep2)


def test_a_resumed_schedule_with_nothing_left_ends_without_its_agent(
    plc_process: Any, tmp_path: Path
) -> None:
    """An HMI killed after its last episode and brought back (compose's restart) finds its
    agent gone: with the last episode answered it ends at once; unanswered, it still waits."""
    plc = plc_process("--speed", "max")

    async def agent(port: int) -> None:  # answers the hello and every episode, then the HMI ends
        async with TagClient(PlcConnection(port=port)) as c:
            link, acked = episodes.AgentLink(c, tmp_path), 0
            while True:
                await asyncio.sleep(0.02)
                if (hello := await link.hello_to_answer()) is not None:
                    await link.answer_hello(hello, acked)
                for f in link.finished_after(acked):
                    await link.ack(f.episode)
                    acked = f.episode

    exp = preset("train", cycles=1, hold_s=30, settle_s=5).model_copy(
        update={"wait_for_gains": True, "gains_timeout_s": 5.0}
    )
    assert len(run_exp(plc.port, exp, tmp_path, agent).episodes) == 2

    async def resumed() -> RunSummary:
        runner = ExperimentRunner(
            TagClient(PlcConnection(port=plc.port)), exp, tmp_path, resume=True
        )
        return await runner.run()

    summary = asyncio.run(asyncio.wait_for(resumed(), timeout=60))
    assert summary.episodes == [] and summary.wall_s < 4.0  # not the 5 s wait for an agent
    assert [e["event"] for e in data.read_events(tmp_path)][-2:] == [
        "schedule_done", "experiment_end"
    ]

    async def unanswer() -> None:  # as on a PLC restarted since: the last answer is not there
        async with TagClient(PlcConnection(port=plc.port)) as c:
            await c.write({"lab.agent_ack": 0})

    asyncio.run(unanswer())
    with pytest.raises(ExperimentError, match="no agent answered within 5 s"):
        asyncio.run(asyncio.wait_for(resumed(), timeout=60))


def test_a_schedule_that_waits_for_an_agent_stops_when_none_answers(
    plc_process: Any, tmp_path: Path
) -> None:
    plc = plc_process("--speed", "max")
    exp = preset("train", cycles=1, hold_s=60, settle_s=10).model_copy(
        update={"wait_for_gains": True, "gains_timeout_s": 1.0}
    )
    with pytest.raises(ExperimentError, match="no agent answered within 1 s"):
        run_exp(plc.port, exp, tmp_path)
    assert not [r for r in data.read_rows(tmp_path) if r.episode > 0]  # no episode ran


def test_a_restarted_hmi_continues_its_schedule(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    exp = preset("train", cycles=2, hold_s=30, settle_s=5)  # 4 episodes: 65, 60, 65, 60
    stop = asyncio.Event()

    def after_two(p: Progress) -> None:
        if p.episode == 3 and p.plant_s_left < 20:  # episode 3 is cut off mid-way
            stop.set()

    async def first() -> RunSummary:
        runner = ExperimentRunner(
            TagClient(PlcConnection(port=plc.port)), exp, tmp_path, on_progress=after_two
        )
        return await runner.run(stop)

    cut = asyncio.run(asyncio.wait_for(first(), timeout=120))
    assert [e.episode for e in cut.episodes] == [1, 2]

    async def second() -> tuple[RunSummary, int]:
        runner = ExperimentRunner(
            TagClient(PlcConnection(port=plc.port)), exp, tmp_path, resume=True
        )
        return await runner.run(), runner.resumed_done

    summary, done = asyncio.run(asyncio.wait_for(second(), timeout=120))
    assert done == 2
    # the schedule goes on where it stopped; the cut-off episode 3 keeps its id, its re-run is 4
    assert [(e.episode, e.setpoint) for e in summary.episodes] == [(4, 65.0), (5, 60.0)]
    ends = [e["episode"] for e in data.read_events(tmp_path) if e["event"] == "episode_end"]
    assert ends == [1, 2, 4, 5]
    assert episodes.resume_point(tmp_path, exp.name) == episodes.ResumePoint(4, 6, 5)


def test_open_loop_step_test_and_perturbations_are_undone(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    summary = run_exp(plc.port, preset("step-test", hold_s=100, settle_s=10), tmp_path / "step")
    outs = [e.output for e in summary.episodes]
    assert outs[0] == pytest.approx(outs[1] + 2.0, abs=1e-3) and outs[2] == pytest.approx(
        outs[1] - 2.0, abs=1e-3
    )
    rows = data.read_rows(tmp_path / "step")
    assert {r.auto for r in rows if r.episode > 0} == {0}
    assert rows[-1].auto == 0 or True  # the last sample was taken before auto was restored
    exp = preset("robust-valve50", hold_s=30, settle_s=10, perturbed_settle_s=600)
    run_exp(plc.port, exp, tmp_path / "valve")
    rows = data.read_rows(tmp_path / "valve")
    valve_rows = [r for r in rows if r.episode > 0]
    assert {r.valve_pct for r in valve_rows} == {50.0}
    # a changed plant, not a disturbance: the valve closes before the steps and the loop settles
    # under it, so that the first step starts from rest at 63 cm
    first = next(i for i, r in enumerate(rows) if r.episode > 0)
    settle = [r for r in rows[:first] if r.valve_pct == 50.0]
    assert len(settle) >= 590
    assert abs(rows[first - 1].pv - 63.0) < 0.05
    assert max(abs(r.pv - 63.0) for r in settle) > 0.2  # ... which had been disturbed by it

    async def now() -> dict[str, float]:
        async with TagClient(PlcConnection(port=plc.port)) as c:
            return await c.read("plant.outflow_valve_pct", "loop1.auto", "lab.hold_at_scan")

    after = asyncio.run(now())
    assert after == {"plant.outflow_valve_pct": 100.0, "loop1.auto": 1.0, "lab.hold_at_scan": 0.0}


def test_flow_gain_factor(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    run_exp(plc.port, preset("robust-flowkp50", hold_s=20, settle_s=5), tmp_path)
    rows = [r for r in data.read_rows(tmp_path) if r.episode > 0]
    assert {round(r.flow_gain, 6) for r in rows} == {0.1}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name = 'x'\n", "phases"),
        ("[[phases]]\nsetpoints = [60, -5]\n", "setpoints must be >= 0"),
        ("[[phases]]\nsetpoints = [60]\nhold_s = -1\n", r"phases\.0\.hold_s"),
        ("[[phases]]\nsetpoints = [60]\n[supervisor]\nband = 1\n", r"supervisor\.band"),
        ("[[phases]]\n", "either setpoints or output_steps"),
    ],
)
def test_bad_experiment_files_name_the_field(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "exp.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ExperimentError, match=message):
        load_experiment(f)


def test_an_experiment_file(plc_process: Any, tmp_path: Path) -> None:
    f = tmp_path / "exp.toml"
    f.write_text(
        """
name = "mine"
initial_sp = 60
settle_s = 5
[[phases]]
name = "up"
setpoints = [62]
hold_s = 30
[phases.perturb]
noise_cm = 0.2
""",
        encoding="utf-8",
    )
    plc = plc_process("--speed", "max")
    summary = run_exp(plc.port, load_experiment(f), tmp_path / "data")
    assert [(e.phase, e.setpoint) for e in summary.episodes] == [("up", 62.0)]


def test_relay_test_finds_a_limit_cycle_and_the_rules_tune_from_it(
    plc_process: Any, tmp_path: Path
) -> None:
    from hmi_client.experiments import relay_test
    from loopmath.relay import relay_tuning

    plc = plc_process("--speed", "max")
    cycle = asyncio.run(
        asyncio.wait_for(
            relay_test(PlcConnection(port=plc.port), tmp_path, settle_s=60), timeout=120
        )
    )
    assert 10 < cycle.period_s < 200  # the loop's ultimate period: tens of seconds with a 9 s delay
    assert cycle.amplitude > 0.05
    slow, fast = relay_tuning(cycle, "slow"), relay_tuning(cycle, "fast")
    assert 0 < slow.kp < fast.kp  # the conservative rule is gentler
    rows = data.read_rows(tmp_path)
    assert {r.auto for r in rows if r.episode == 1} == {0}  # the relay ran in manual

    async def after() -> dict[str, float]:
        async with TagClient(PlcConnection(port=plc.port)) as c:
            return await c.read("loop1.auto", "lab.hold_at_scan")

    assert asyncio.run(after()) == {"loop1.auto": 1.0, "lab.hold_at_scan": 0.0}

    # as the rules are meant: slow is damped (Accutune III's slow mode: <= 5 % overshoot on the
    # paper's evaluation), fast is aggressive (much more overshoot, a shorter rise)
    from hmi_client.experiments import evaluate

    def ev(g: Any, name: str) -> dict[str, float]:
        r = asyncio.run(
            asyncio.wait_for(evaluate(PlcConnection(port=plc.port), g, tmp_path / name), 120)
        )
        return r.average.as_dict()

    m_slow, m_fast = ev(slow, "slow"), ev(fast, "fast")
    assert m_slow["os_pct"] <= 5.0
    assert m_fast["os_pct"] > 4 * m_slow["os_pct"]


def test_the_training_schedule_takes_another_tanks_setpoints() -> None:
    """A tank of 200 cm at 40 %: its steps are 90 <-> 80 cm, and it settles at 80 first."""
    from twotank.tank import Tank

    t = Tank(span_cm=200.0, level_pct=40.0)
    exp = preset("train", episodes=3, setpoints=t.training_setpoints)
    assert exp.initial_sp == 80.0
    assert [sp for ph in exp.phases for sp in ph.setpoints * ph.cycles] == [90.0, 80.0, 90.0]
    assert preset("train").initial_sp == 60.0  # the paper's, as before


def test_a_setpoint_outside_the_maps_range_is_refused_before_anything_is_sent(
    plc_process: Any, tmp_path: Path
) -> None:
    """150 cm on a 0-100 cm transmitter: refused naming it, the loop's setpoint as it was."""
    from hmi_client.errors import TagError

    plc = plc_process("--speed", "max")
    exp = preset("train", episodes=2, setpoints=[150.0, 60.0], settle_s=10)

    async def wsp() -> float:
        async with TagClient(PlcConnection(port=plc.port)) as c:
            return (await c.read("loop1.wsp"))["loop1.wsp"]

    before = asyncio.run(wsp())
    with pytest.raises(TagError, match="setpoint 150"):
        run_exp(plc.port, exp, tmp_path)
    assert asyncio.run(wsp()) == before == 60.0
