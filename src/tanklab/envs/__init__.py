"""Gymnasium environments. Two go over Modbus/TCP to a PLC at every step (the soft-PLC they
start for themselves, or the one at ``host``); one is the fast path, in process, over the
family of tanks:

    import gymnasium as gym
    env = gym.make("tanklab.envs:LevelLoop-v0")          # the agent is the level controller
    env = gym.make("tanklab.envs:PidTuning-v0", host="10.0.0.5", port=502)  # the agent tunes
    env = gym.make_vec("tanklab.envs:TankFamily-v0", num_envs=64)  # tunes 64 simulated tanks

Of the Modbus two:
Both take ``host`` (None: start a soft-PLC on a free loopback port, stopped by ``close()``),
``port``, ``unit`` and ``speed`` (the started soft-PLC's; ``"max"`` by default), step the PLC in
lockstep (``lab.hold_at_scan``) and pass ``reset(seed=...)`` to the PLC's noise
(``lab.seed``). ``env.unwrapped.address`` is the PLC's (host, port).

Every action space is [-1, 1] and every observation a bounded vector (``tanklab.envs.scale``);
``env.unwrapped.action_for(...)`` gives the action of given gains (or, on ``LevelLoop-v0``, of
an output in %).
"""

from __future__ import annotations

import gymnasium as gym
import structlog

from labcore import logs
from tanklab.envs.family import TankFamilyEnv, TankFamilyVectorEnv
from tanklab.envs.level_loop import LevelLoopEnv
from tanklab.envs.pid_tuning import PidTuningEnv

if not structlog.is_configured():  # a notebook or a script of its own: warnings, not every write
    logs.configure(level="warning", json=False)

for _id, _entry in (
    ("LevelLoop-v0", "tanklab.envs.level_loop:LevelLoopEnv"),
    ("PidTuning-v0", "tanklab.envs.pid_tuning:PidTuningEnv"),
):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, disable_env_checker=False)
if "TankFamily-v0" not in gym.registry:
    gym.register(
        id="TankFamily-v0",
        entry_point="tanklab.envs.family:TankFamilyEnv",
        vector_entry_point="tanklab.envs.family:TankFamilyVectorEnv",
        disable_env_checker=False,
    )

__all__ = ["LevelLoopEnv", "PidTuningEnv", "TankFamilyEnv", "TankFamilyVectorEnv"]
