"""The agent through the lab: HMI experiment waiting for gains, agent writing them over Modbus."""

from __future__ import annotations

import asyncio
import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hc900 import Tuning
from hmi_client import data
from hmi_client.config import PlcConnection
from hmi_client.experiments import ExperimentRunner, Progress, Supervisor, preset
from hmi_client.tags import TagClient
from rl_agent.config import AgentConfig
from rl_agent.replay import FILTER_WARMUP, observations
from rl_agent.trainer import Trainer


def G(kp: float, ki: float, kd: float) -> Tuning:
    return Tuning(kp=kp, ki=ki, kd=kd)


def read_plc(port: int, *names: str) -> dict[str, float]:
    async def go() -> dict[str, float]:
        async with TagClient(PlcConnection(port=port)) as c:
            return await c.read(*names)

    return asyncio.run(go())


@pytest.mark.parametrize("on_policy_last", [False, True])
def test_agent_writes_gains_each_episode(
    on_policy_last: bool, plc_process: Any, tmp_path: Path
) -> None:
    plc = plc_process("--speed", "max", "--start-held")
    # the critics alone learn from episode 1's data: the actor's first step follows episode 2's.
    # Ms <= 2: the paper's start (Ms 1.62 on the default model) passes the check as it is, so
    # what is written after episode 1 is the start (at 1.6 it is projected onto the wall)
    cfg = AgentConfig(
        updates_per_episode=20, batch_size=32, hidden=16, seed=1, critic_warmup=1, max_ms=2.0,
        on_policy_last=on_policy_last,
    )  # fmt: skip
    exp = preset("train", cycles=2, hold_s=60, settle_s=20).model_copy(
        update={"wait_for_gains": True, "gains_timeout_s": 60}
    )

    async def go() -> Any:
        hmi = asyncio.create_task(
            ExperimentRunner(TagClient(PlcConnection(port=plc.port)), exp, tmp_path).run()
        )
        await asyncio.sleep(0.5)  # the HMI first: its hello waits for the agent
        trainer = Trainer(cfg, TagClient(PlcConnection(port=plc.port)), tmp_path, episodes=4)
        t = asyncio.create_task(trainer.run())
        summary = await hmi
        return summary, await asyncio.wait_for(t, timeout=60)

    summary, state = asyncio.run(asyncio.wait_for(go(), timeout=180))
    assert [e.episode for e in summary.episodes] == [1, 2, 3, 4]
    assert [h.episode for h in state.history] == [1, 2, 3, 4]
    assert all(h.written for h in state.history)
    kp0, ki0, kd0, _ = cfg.initial_gains
    first, second = state.history[0], state.history[1]
    assert (first.kp, first.ki, first.kd) == pytest.approx((kp0, ki0, kd0), rel=1e-12)
    assert (second.kp, second.ki, second.kd) != pytest.approx((kp0, ki0, kd0), rel=1e-6)
    assert first.written_kp != first.kp  # explored around the start all the same
    # the draws: after each episode but the last; with on_policy_last, not before the last
    # either, which then runs the actor's own gains, and the final write is the actor's
    assert [h.explored for h in state.history] == [True, True, not on_policy_last, False]
    if on_policy_last:
        third = state.history[2]
        assert third.written_gains == third.tuning
    assert state.history[-1].written_gains == state.history[-1].tuning
    v = read_plc(plc.port, "loop1.gain", "loop1.reset", "loop1.rate", "loop1.ktau", "lab.agent_ack")
    last = state.history[-1]
    assert v["loop1.gain"] == pytest.approx(last.kp, rel=1e-6)
    assert v["loop1.reset"] == pytest.approx(60 * last.ki / last.kp, rel=1e-5)
    assert v["loop1.ktau"] == pytest.approx(last.ktau, rel=1e-6)
    assert v["lab.agent_ack"] == 4
    with open(tmp_path / "agent" / "gains.csv", encoding="utf-8") as f:
        hist = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in hist] == [1, 2, 3, 4]
    # episode 2 ran with the gains the agent wrote after episode 1
    rows2 = [r for r in data.read_rows(tmp_path) if r.episode == 2]
    assert rows2[0].kp == pytest.approx(state.history[0].written_kp, rel=1e-5)
    assert (tmp_path / "agent" / "checkpoint.pt").exists()


def test_a_restarted_hmi_pairs_up_with_the_running_agent(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max", "--start-held")
    cfg = AgentConfig(updates_per_episode=10, batch_size=32, hidden=16, seed=1)
    exp = preset("train", cycles=2, hold_s=40, settle_s=10).model_copy(
        update={"wait_for_gains": True, "gains_timeout_s": 60}
    )
    conn = PlcConnection(port=plc.port)

    async def go() -> Any:
        trainer = Trainer(cfg, TagClient(conn), tmp_path, episodes=4)
        agent = asyncio.create_task(trainer.run())
        stop = asyncio.Event()

        def cut(p: Progress) -> None:  # the HMI dies in episode 3, after the agent answered 2
            if p.episode == 3:
                stop.set()

        first = await ExperimentRunner(TagClient(conn), exp, tmp_path, on_progress=cut).run(stop)
        t0 = time.monotonic()
        second = await ExperimentRunner(TagClient(conn), exp, tmp_path, resume=True).run()
        return first, second, time.monotonic() - t0, await asyncio.wait_for(agent, timeout=60)

    first, second, waited, state = asyncio.run(asyncio.wait_for(go(), timeout=240))
    assert [e.episode for e in first.episodes] == [1, 2]
    assert [(e.episode, e.setpoint) for e in second.episodes] == [(4, 65.0), (5, 60.0)]
    # the agent answered every finished training episode, the cut-off one (3) never
    assert [h.episode for h in state.history] == [1, 2, 4, 5]
    events = data.read_events(tmp_path)
    assert not [e for e in events if e["event"] == "gains_timeout"]
    assert waited < 50  # well inside one gains timeout (60 s): no wait ran out
    rows4 = [r for r in data.read_rows(tmp_path) if r.episode == 4]
    assert rows4[0].kp == pytest.approx(state.history[1].written_kp, rel=1e-5)


def test_out_of_bounds_gains_are_never_written(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max")
    cfg = AgentConfig(bounds={"kp": (0.1, 3.0)})  # type: ignore[arg-type]  # the start, kp = 4, is outside
    trainer = Trainer(cfg, TagClient(PlcConnection(port=plc.port)), tmp_path, episodes=1)

    async def go() -> bool:
        async with trainer.plc:
            kp, ki, kd, ktau = trainer.actor.as_tuple()
            from rl_agent.history import EpisodeLog

            entry = EpisodeLog(0, kp, ki, kd, ktau, 0, 0, False, 0, kp, ki, kd)
            return await trainer.write_gains(entry)

    before = read_plc(plc.port, "loop1.gain")
    assert asyncio.run(go()) is False
    assert read_plc(plc.port, "loop1.gain") == before


def test_exploration_is_bounded_and_a_fallback_episode_is_learned_from(
    plc_process: Any, tmp_path: Path
) -> None:
    """Wide exploration on a schedule whose supervisor trips at the end of every episode: each
    written tuning stays inside the bounds, the trust region and Ms <= max_ms; each episode is
    recorded as a fallback (the writes explored but for the last two: on_policy_last), and its
    samples still reach replay. The PLC's
    exploration steps on u are on in the training episodes and off once training is over."""
    from rl_agent.safety import ms, within_trust

    plc = plc_process("--speed", "max", "--start-held")
    cfg = AgentConfig(
        updates_per_episode=10, batch_size=32, hidden=16, seed=2, explore_std=0.8, explore_u=0.5
    )
    sup = Supervisor(band_cm=1e-6, settle_band_cm=2.0, settle_hold_s=1.0)  # trips every time
    exp = preset("train", episodes=4, hold_s=40, settle_s=20).model_copy(
        update={"wait_for_gains": True, "gains_timeout_s": 60, "supervisor": sup}
    )
    sizes: list[int] = []

    async def go() -> Any:
        trainer = Trainer(
            cfg, TagClient(PlcConnection(port=plc.port)), tmp_path, episodes=4,
            on_episode=lambda h: sizes.append(len(trainer.replay)),
        )  # fmt: skip
        t = asyncio.create_task(trainer.run())
        summary = await ExperimentRunner(
            TagClient(PlcConnection(port=plc.port)), exp, tmp_path
        ).run()
        return summary, await asyncio.wait_for(t, timeout=60)

    summary, state = asyncio.run(asyncio.wait_for(go(), timeout=180))
    assert summary.fallbacks == 4
    hist = state.history
    assert [bool(h.fallback) for h in hist] == [True] * 4
    # the last two are the actor's own: the last episode runs its gains (on_policy_last)
    assert [h.explored for h in hist] == [True, True, False, False]
    assert sizes == sorted(set(sizes)) and sizes[0] > 0  # every episode added transitions
    prev = G(*cfg.initial_gains[:3])
    for h in hist:
        g = h.written_gains
        assert within_trust(g, prev, cfg.trust_step, cfg.trust_floor)
        assert ms(g, cfg.model, dt=1.0, tf=0.1) <= cfg.max_ms
        assert cfg.bounds.kp[0] <= g.kp <= cfg.bounds.kp[1]
        prev = g
    with open(tmp_path / "agent" / "gains.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert [r["explored"] for r in rows] == ["1", "1", "0", "0"]
    assert all("end of the timer" in r["fallback"] for r in rows)
    # what ran in episode 2 is what the agent wrote after episode 1
    rows2 = [r for r in data.read_rows(tmp_path) if r.episode == 2]
    assert rows2[0].kp == pytest.approx(hist[0].written_kp, rel=1e-5)
    # the recorded output departs from the law by the exploration steps, sd explore_u
    obs, _, _ = observations(rows2, dt=1.0, tf=0.1, pv_span=(0.0, 100.0))
    law = [
        r.kp * o[0] + r.ki * o[1] + r.kd * o[2] + r.ktau * o[3] + o[4]
        for r, o in zip(rows2[1:], obs, strict=True)
    ]
    steps = np.array([r.u_hat for r in rows2[1:]]) - np.array(law)
    assert 0.35 < float(steps[FILTER_WARMUP:].std()) < 0.65
    assert float(np.abs(steps[FILTER_WARMUP:]).max()) <= 3 * cfg.explore_u + 1e-3  # clipped
    assert read_plc(plc.port, "lab.explore_pct") == {"lab.explore_pct": 0.0}  # off after training


def test_resume_after_kill_9_loses_no_episode(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "max", "--start-held")
    agent = [
        sys.executable,
        "-m",
        "rl_agent.cli",
        "train",
        "--port",
        str(plc.port),
        "--data",
        str(tmp_path),
        "--episodes",
        "4",
        "--updates",
        "10",
        "--json",
    ]
    first = subprocess.Popen(
        agent, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    exp = preset("train", cycles=2, hold_s=40, settle_s=10).model_copy(
        update={"wait_for_gains": True, "gains_timeout_s": 60}
    )

    async def hmi() -> Any:
        return await ExperimentRunner(TagClient(PlcConnection(port=plc.port)), exp, tmp_path).run()

    def killer() -> (
        None
    ):  # kill -9 the agent once it has checkpointed episode 2 (maybe before its ack)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            hist = tmp_path / "agent" / "gains.csv"
            if hist.exists() and len(hist.read_text().splitlines()) >= 3:
                first.send_signal(signal.SIGKILL)
                return
            time.sleep(0.01)

    async def scenario() -> Any:
        task = asyncio.create_task(hmi())
        await asyncio.to_thread(killer)
        await asyncio.to_thread(first.wait, 10)
        second = await asyncio.create_subprocess_exec(
            *agent,
            "--resume",
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
        )
        out, err = await asyncio.wait_for(second.communicate(), timeout=120)
        assert second.returncode == 0, err.decode()
        return await asyncio.wait_for(task, timeout=60), json.loads(out)

    summary, result = asyncio.run(asyncio.wait_for(scenario(), timeout=240))
    assert first.returncode == -signal.SIGKILL
    assert [e.episode for e in summary.episodes] == [1, 2, 3, 4]
    assert [g["episode"] for g in result["gains"]] == [1, 2, 3, 4]  # nothing lost, nothing twice
    assert read_plc(plc.port, "lab.agent_ack")["lab.agent_ack"] == 4


@pytest.mark.parametrize("mirrored", [False, True])
def test_mirrored_exploration_draws_each_second_tuning_the_other_side(
    mirrored: bool, tmp_path: Path
) -> None:
    """With explore_mirrored, the draws come in pairs either side of the actor's gains (in log
    space for kp and ki, in seconds for kd); without it, each is fresh. Neither changes what
    the safety check lets through, and the first draw of each pair is the unmirrored one."""
    from rl_agent.history import EpisodeLog

    def draws(on: bool) -> list[Tuning]:
        cfg = AgentConfig(explore_mirrored=on, max_ms=5.0, trust_step=1.0, seed=3)
        trainer = Trainer(cfg, TagClient(PlcConnection(port=1)), tmp_path / str(on), episodes=9)
        trainer.dt, trainer.tf = 1.0, cfg.tf
        kp, ki, kd, ktau = 4.0, 0.05, 8.0, 0.1
        out = []
        for ep in range(1, 5):  # the actor's gains held: only the draws move
            entry = EpisodeLog(ep, kp, ki, kd, ktau, 0, 0, False, 0)
            trainer.propose(entry, G(kp, ki, kd), last=False)
            assert entry.explored and entry.refused == 0 and not entry.clipped
            trainer.state.history.append(entry)  # as the trainer's loop does
            out.append(entry.written_gains)
        return out

    plain, got = draws(False), draws(mirrored)
    log = [np.log([g.kp / 4.0, g.ki / 0.05]) for g in got]
    assert got[0] == plain[0] and got[2] == (plain[2] if not mirrored else plain[1])
    for a, b, ga, gb in ((log[0], log[1], got[0], got[1]), (log[2], log[3], got[2], got[3])):
        if mirrored:
            assert a == pytest.approx(-b, abs=1e-12)
            assert ga.kd - 8.0 == pytest.approx(8.0 - gb.kd, abs=1e-12)
        else:
            assert np.abs(a + b).max() > 1e-3
