"""``PidTuning-v0``: the agent is the tuner. One step is one training episode.

The action is in [-1, 1]^3 and asks for (kp, ki [1/s], kd [s]) on a log scale within ``bounds``
(``rl_agent.config.GainBounds``; ``tanklab.envs.scale``, and ``env.unwrapped.action_for(kp, ki,
kd)`` for the action of a tuning). They are written as the level loop's Gain, Reset and Rate
(each within its register's range) with the loop in automatic. The episode then holds the next
setpoint of the paper's training schedule (65, 60, 65, ... cm) for ``hold_s`` plant seconds. The
observation is that response's features (IAE, ISE, TV, TV_u, overshoot as a fraction, settling
time as a fraction of the hold: the paper's metrics, ``loopmath.metrics``), each as log1p(x) /
10 in [0, 1], and the gains in force as the action that holds them; ``info["metrics"]`` has the
metrics as they are. The reward is minus the episode's cost: the mean over its samples of a cost
of the paper by name (default ``abs_du2``: |e| + w du^2, w = ``du2_weight``). ``episodes`` steps
make an episode of the environment (the paper's budget: 15), then it is truncated. ``reset``
writes the starting gains (``options={"gains": (kp, ki, kd)}``, default the paper's start from
``init_kp``) and settles the loop at the schedule's last setpoint for ``settle_s``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hc900 import LEVEL, HC900Tuning, Tuning, paper_start
from rl_agent.config import GainBounds
from rl_agent.rewards import DU2_WEIGHT
from tanklab.envs.base import (
    RESPONSE,
    Act,
    Obs,
    PlcEnv,
    check_schedule,
    named_cost,
    response_features,
)
from tanklab.envs.scale import GainScale, squash, tuning_obs_space

TRAINING_SETPOINTS = (65.0, 60.0)


class PidTuningEnv(PlcEnv):
    def __init__(
        self,
        host: str | None = None,
        port: int = 502,
        unit: int = 1,
        speed: str | float = "max",
        *,
        episodes: int = 15,
        hold_s: float = 240.0,
        settle_s: float = 300.0,
        reward: str = "abs_du2",
        du2_weight: float = DU2_WEIGHT,
        init_kp: float = 4.0,
        bounds: GainBounds | None = None,
        setpoints: Sequence[float] = TRAINING_SETPOINTS,
        noise_cm: float | None = None,
        timeout_s: float = 5.0,
    ) -> None:
        self._cost = named_cost(reward, du2_weight)
        check_schedule(episodes, hold_s, settle_s, min_hold_s=1e-9)
        if not setpoints:
            raise ValueError("setpoints: at least one")
        self.episodes, self.hold_s, self.settle_s = episodes, hold_s, settle_s
        self.reward_name = reward
        self.bounds = bounds or GainBounds()
        self.start = paper_start(init_kp)
        self.setpoints = tuple(float(s) for s in setpoints)
        b = self.bounds
        self.scale = GainScale.of(b.kp, b.ki, b.kd)  # a bad range is refused before a PLC starts
        self._connect(host, port, unit, speed, noise_cm, timeout_s)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.observation_space = tuning_obs_space(len(RESPONSE))
        self.dt = self.session.timing.dt
        self._tags = {t: self.session.tags.tag(t) for t in LEVEL.tuning}
        self._i = 0
        self._gains = self.start
        self._ready = False

    def _write_gains(self, g: Tuning) -> Tuning:
        """``g`` as Gain/Reset/Rate, each within its register's range; the gains in force."""
        hc = self.session.tags.tuning_for(g)
        vals = {}
        for name, v in LEVEL.tuning_values(hc).items():
            tag = self._tags[name]
            vals[name] = min(max(v, tag.lo), tag.hi)
        self.session.write({**vals, LEVEL["auto"]: 1.0})
        back = self.session.read(*LEVEL.tuning)
        return Tuning.from_hc900(HC900Tuning(**{k.split(".")[1]: back[k] for k in LEVEL.tuning}))

    def action_for(self, kp: float, ki: float, kd: float) -> Act:
        """The action that asks for these gains."""
        return self.scale.action(kp, ki, kd)

    def _obs(self, m: dict[str, float] | None) -> Obs:
        resp = [m[k] for k in RESPONSE] if m is not None else [0.0] * len(RESPONSE)
        return np.asarray([*squash(resp), *self.scale.of_tuning(self._gains)], dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.session.seed(seed)
        start = self.start
        if options and "gains" in options:
            g = options["gains"]
            start = g if isinstance(g, Tuning) else Tuning(kp=g[0], ki=g[1], kd=g[2])
        self._gains = self._write_gains(start)
        # at rest (where the PLC can) with the start in force, then settled at the last setpoint
        rigged = self.session.reset_rig({LEVEL["wsp"]: self.setpoints[-1]})
        for _ in range(max(1, round(self.settle_s / self.dt))):
            self.session.next_sample()
        self._i = 0
        self._ready = True
        return self._obs(None), {"gains": self._gains.model_dump(), "episodes_done": 0,
                                 "rig_reset": rigged}  # fmt: skip

    def step(self, action: Act) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise gym.error.ResetNeeded("call reset() before step()")
        kp, ki, kd = self.scale.gains(action)
        self._gains = self._write_gains(Tuning(kp=kp, ki=ki, kd=kd))
        sp = self.setpoints[self._i % len(self.setpoints)]
        now = self.session.current()
        self.session.write({LEVEL["wsp"]: sp})
        ys, us = [now.pv], [now.out]
        for _ in range(max(3, round(self.hold_s / self.dt))):
            s = self.session.next_sample()
            ys.append(s.pv)
            us.append(s.out)
        y, u = np.asarray(ys), np.asarray(us)
        cost = float(np.mean(self._cost(sp - y[1:], np.diff(u))))
        m = response_features(y, sp, u, self.dt, self.hold_s)
        self._i += 1
        info = {"episodes_done": self._i, "setpoint": sp, "gains": self._gains.model_dump(),
                "cost": cost, "metrics": m}  # fmt: skip
        return self._obs(m), -cost, False, self._i >= self.episodes, info
