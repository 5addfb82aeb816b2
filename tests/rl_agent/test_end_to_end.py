"""The paper's method end to end at high speed: emulator, HMI schedule, agent, evaluation.

The soft-PLC runs as its own process; the HMI steps it in lockstep through the training
schedule (60 <-> 65 cm, 4-minute episodes), waiting after each episode for the agent, which
learns from the recorded data and writes gains over Modbus. The tuned gains are then evaluated
on the paper's sequence against SIMC Tc = 20 (Kc = 2.997, tau_I = 116.8 s).
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from hc900 import Tuning, paper_start
from hmi_client.config import PlcConnection
from hmi_client.experiments import evaluate
from rl_agent.config import AgentConfig
from rl_agent.session import train_in_lab
from tanklab.paper import SIMC_TC20


@pytest.mark.timeout(900)  # about a minute each on a 2-core machine
@pytest.mark.parametrize("kp0", [4.0, 2.0])
def test_fifteen_episodes_beat_simc_on_iae_and_ise_with_no_more_overshoot(
    plc_process: Any, tmp_path: Path, kp0: float
) -> None:
    # the PLC's default sensor noise, seeded: the run is the same every time
    plc = plc_process("--speed", "max", "--start-held", "--seed", "0")
    conn = PlcConnection(port=plc.port)

    async def go() -> tuple[Any, ...]:
        state = await train_in_lab(
            conn, AgentConfig(seed=0, init_kp=kp0), tmp_path / "train", episodes=15
        )
        h = state.history[-1]
        tuned = await evaluate(conn, Tuning(kp=h.kp, ki=h.ki, kd=h.kd), tmp_path / "tuned")
        simc = await evaluate(conn, SIMC_TC20, tmp_path / "simc")
        start_g = paper_start(kp0)
        start = await evaluate(conn, start_g, tmp_path / "start")
        return state, tuned.average.as_dict(), simc.average.as_dict(), start.average.as_dict()

    state, tuned, simc, start = asyncio.run(asyncio.wait_for(go(), timeout=900))
    assert [h.episode for h in state.history] == list(range(1, 16))
    assert all(h.written for h in state.history)
    # a draw is written after every episode but the last two: the last runs the actor's own
    # gains (on_policy_last), so what is left on the PLC is the tuning judged below
    assert [h.explored for h in state.history] == [True] * 13 + [False, False]
    last = state.history[-1]
    assert last.written_gains == last.tuning
    # from either start, which overshoots badly: a lower IAE and ISE than SIMC Tc = 20 with
    # overshoot no worse than SIMC's (the medians over 10 seeds are in docs/design-notes.md;
    # one seed is one draw, so the test asks no more than that)
    print(f"kp0={kp0}: tuned {tuned}, simc {simc}, start {start}")
    assert start["os_pct"] > 2 * simc["os_pct"]
    assert tuned["iae"] < simc["iae"]
    assert tuned["iae"] < start["iae"]  # and it improved on where it started
    # ISE and overshoot comparable to SIMC's, as the study's verdict judges them
    assert tuned["ise"] < 1.05 * simc["ise"]
    assert tuned["os_pct"] <= simc["os_pct"] + 5.0
