"""The Gymnasium environments, each step over Modbus/TCP to a real soft-PLC process."""

from __future__ import annotations

import asyncio
import re
import socket
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from hc900 import HC900Tuning, Tuning
from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient
from rl_agent.config import GainBounds
from tanklab.envs import LevelLoopEnv, PidTuningEnv
from tanklab.envs.scale import unsquash

pytestmark = pytest.mark.timeout(300)
ROOT = Path(__file__).resolve().parents[2]

SHORT_TUNING = {"episodes": 2, "hold_s": 30.0, "settle_s": 10.0}


def read(address: tuple[str, int], *names: str) -> dict[str, float]:
    """Another Modbus client's view of the PLC."""

    async def go() -> dict[str, float]:
        async with TagClient(PlcConnection(host=address[0], port=address[1])) as plc:
            return await plc.read(*names)

    return asyncio.run(asyncio.wait_for(go(), timeout=20))


def listening(address: tuple[str, int]) -> bool:
    try:
        with socket.create_connection(address, timeout=1):
            return True
    except OSError:
        return False


@pytest.mark.parametrize(
    ("env_id", "kw"),
    [("tanklab.envs:LevelLoop-v0", {"hold_s": 20.0}), ("tanklab.envs:PidTuning-v0", SHORT_TUNING)],
)
def test_each_passes_gymnasiums_and_sb3s_checks_and_close_stops_its_plc(
    env_id: str, kw: dict[str, Any]
) -> None:
    env = gym.make(env_id, **kw)
    address = env.unwrapped.address  # type: ignore[attr-defined]
    try:
        assert address[0] == "127.0.0.1" and listening(address)
        # the checkers' advice taken (normalised, symmetric actions; bounded 1-D observations):
        # not one warning from either
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=True)  # incl. same seed -> same steps
            sb3_check_env(env.unwrapped, warn=True)
        # the checkers warn with UserWarning (a socket's ResourceWarning from the GC is not theirs)
        assert [str(w.message) for w in seen if issubclass(w.category, UserWarning)] == []
        assert env.action_space.low.tolist() == [-1.0] * env.action_space.shape[0]
        assert env.action_space.high.tolist() == [1.0] * env.action_space.shape[0]
        assert len(env.observation_space.shape) == 1
        assert np.isfinite(env.observation_space.low).all()
        assert np.isfinite(env.observation_space.high).all()
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
    finally:
        env.close()
    assert not listening(address)


def test_level_loop_writes_the_output_in_manual_and_rewards_the_papers_cost() -> None:
    env = LevelLoopEnv(hold_s=5.0)
    try:
        obs, info = env.reset(seed=1, options={"setpoint": 65.0})
        assert info["rig_reset"] and obs.shape == (50,) and not obs.any()
        assert info["pv_cm"] == pytest.approx(60.0, abs=0.1)  # at rest at the initial level
        assert (env.u_lo, env.u_hi) == (0.0, 100.0)  # -1 .. 1 is the loop's output limits
        assert env.output_of(np.array([-1.0])) == 0.0 and env.output_of(np.array([1.0])) == 100.0
        total, truncated, t = 0.0, False, 0
        u = env.action_for(42.0)
        assert u[0] == pytest.approx(-0.16)
        while not truncated:
            obs, r, terminated, truncated, info = env.step(u)
            assert not terminated
            t += 1
            if t > 1:  # |e| + 0.1 du^2 with du = 0 once the output stays at 42 %
                assert float(r) == pytest.approx(-abs(65.0 - info["pv_cm"]), rel=1e-6)
            total += float(r)
        assert t == env.steps == 5
        seen = read(env.address, "loop1.out", "loop1.auto", "loop1.wsp", "sample.out")
        assert seen == {"loop1.out": pytest.approx(42.0), "loop1.auto": 0.0,
                        "loop1.wsp": 65.0, "sample.out": pytest.approx(42.0)}  # fmt: skip
        assert obs[-1] == pytest.approx(0.42)  # u_prev over its 100 %, the newest row last
        assert obs.reshape(10, 5)[-1, 4] == obs[-1] and obs.min() >= -1 and obs.max() <= 1
        env.step(np.array([5.0], dtype=np.float32))  # outside [-1, 1]: the high limit, 100 %
        assert read(env.address, "loop1.out")["loop1.out"] == 100.0
    finally:
        env.close()


def test_pid_tuning_writes_gain_reset_rate_in_auto() -> None:
    env = PidTuningEnv(**SHORT_TUNING)  # type: ignore[arg-type]
    try:
        obs, info = env.reset(seed=0)
        want = {"kp": 4.0, "ki": 4 / 60, "kd": 0.04, "ktau": 0.1, "tf": 0.1}
        assert info["gains"] == pytest.approx(want, rel=1e-6)
        a = env.action_for(3.0, 0.02, 1.5)
        assert env.action_space.contains(a)
        obs, r, _, truncated, info = env.step(a)
        v = read(env.address, "loop1.gain", "loop1.reset", "loop1.rate", "loop1.auto")
        g = Tuning.from_hc900(HC900Tuning(gain=v["loop1.gain"], reset=v["loop1.reset"],
                                   rate=v["loop1.rate"]))  # fmt: skip
        assert (g.kp, g.ki, g.kd) == pytest.approx((3.0, 0.02, 1.5), rel=1e-5)
        assert v["loop1.auto"] == 1.0 and info["setpoint"] == 65.0 and not truncated
        assert float(r) == pytest.approx(-info["cost"]) and info["cost"] > 0
        assert obs[6:] == pytest.approx(a, abs=1e-5)  # the gains in force, as their action
        # the metrics as log1p(x) / 10, which reads back
        assert unsquash(float(obs[0])) == pytest.approx(info["metrics"]["iae"], rel=1e-5)
        assert 0 < obs[0] < 1 and obs.min() >= -1
        # ki 0 is below the smallest Reset (0.02 repeats/min): the nearest writable is in force
        obs, _, _, truncated, info = env.step(env.action_for(25.0, 0.0, 0.0))
        assert info["gains"]["kp"] == pytest.approx(20.0)  # the bound
        assert info["gains"]["ki"] == pytest.approx(20.0 * 0.02 / 60, rel=1e-5)
        assert truncated and info["setpoint"] == 60.0
    finally:
        env.close()


def test_the_seed_reaches_the_plcs_noise() -> None:
    env = LevelLoopEnv(hold_s=30.0)
    try:

        def pvs(seed: int) -> list[float]:
            env.reset(seed=seed, options={"setpoint": 63.0})
            return [env.step(env.action_for(50.0))[4]["pv_cm"] for _ in range(30)]

        a = pvs(5)
        assert read(env.address, "lab.seed")["lab.seed"] == 5
        assert pvs(5) == a and pvs(6) != a
    finally:
        env.close()


def test_on_a_plc_of_others_it_leaves_the_plc_running_in_auto(plc_process: Any) -> None:
    plc = plc_process("--speed", "max")
    env = gym.make("tanklab.envs:LevelLoop-v0", host="127.0.0.1", port=plc.port, hold_s=5.0)
    assert env.unwrapped.address == ("127.0.0.1", plc.port)  # type: ignore[attr-defined]
    env.reset(seed=2)
    env.step(env.unwrapped.action_for(30.0))  # type: ignore[attr-defined]
    env.close()
    after = read(("127.0.0.1", plc.port), "loop1.auto", "lab.hold_at_scan", "plant.scan_count")
    assert after["loop1.auto"] == 1.0 and after["lab.hold_at_scan"] == 0.0
    later = read(("127.0.0.1", plc.port), "plant.scan_count")
    assert later["plant.scan_count"] > after["plant.scan_count"]  # released: it runs on


@pytest.mark.parametrize(
    ("kw", "field"),
    [({"reward": "best"}, "reward"), ({"hold_s": 0.0}, "hold_s"), ({"history": 0}, "history")],
)
def test_bad_arguments_name_the_field(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LevelLoopEnv(**kw)


def test_bad_tuning_arguments_name_the_field() -> None:
    with pytest.raises(ValueError, match="episodes"):
        PidTuningEnv(episodes=0)
    with pytest.raises(ValueError, match="reward"):
        PidTuningEnv(reward="nope")
    with pytest.raises(ValueError, match="du2_weight"):
        PidTuningEnv(du2_weight=-1.0)
    with pytest.raises(ValueError, match=r"bounds\.kp"):  # no log scale from 0, before a PLC
        PidTuningEnv(bounds=GainBounds(kp=(0.0, 20.0)))


def test_the_sb3_example_trains_td3_on_level_loop() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "sb3_td3_level_loop.py"), "--timesteps", "200",
         "--hold-s", "30"],
        capture_output=True, text=True, timeout=240, check=False, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert re.search(r"TD3 after 200 steps: episode reward -[\d.]+; output held at rest: -[\d.]+",
                     r.stdout), r.stdout  # fmt: skip
    assert "tag_written" not in r.stderr  # the environments log warnings, not every write
