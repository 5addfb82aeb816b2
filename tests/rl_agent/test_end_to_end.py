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

from hc900 import PidGains
from hmi_client.config import PlcConnection
from hmi_client.experiment import evaluate
from rl_agent.config import AgentConfig
from rl_agent.session import train_in_lab
from tanklab.paper import SIMC_TC20


def test_fifteen_episodes_from_kp4_beat_simc_on_iae_with_no_more_overshoot(
    plc_process: Any, tmp_path: Path
) -> None:
    plc = plc_process("--speed", "max", "--start-held")
    conn = PlcConnection(port=plc.port)

    async def go() -> tuple[Any, ...]:
        state = await train_in_lab(
            conn, AgentConfig(seed=0, init_kp=4.0), tmp_path / "train", episodes=15
        )
        h = state.history[-1]
        tuned = await evaluate(conn, PidGains(kp=h.kp, ki=h.ki, kd=h.kd), tmp_path / "tuned")
        simc = await evaluate(conn, SIMC_TC20, tmp_path / "simc")
        start = await evaluate(conn, PidGains(kp=4.0, ki=4 / 60, kd=0.04), tmp_path / "start")
        return state, tuned["average"], simc["average"], start["average"]

    state, tuned, simc, start = asyncio.run(asyncio.wait_for(go(), timeout=900))
    assert [h.episode for h in state.history] == list(range(1, 16))
    assert all(h.written for h in state.history)
    # the criterion: a lower IAE than SIMC Tc = 20 with overshoot no worse than SIMC's
    assert tuned["iae"] < simc["iae"]
    assert tuned["os_pct"] <= simc["os_pct"]
    assert tuned["ise"] < simc["ise"]
    assert start["os_pct"] > 2 * simc["os_pct"]  # ... from a start that overshoots badly
    curve = [h.iae for h in state.history]
    assert min(curve[-3:]) < 0.9 * curve[0]  # the training episodes got better
