"""``LevelLoop-v0``: the agent is the level controller. One step is one level-loop sample.

The action, in [-1, 1], is loop 1's output u from its low limit (-1) to its high limit (+1) (%
of the flow span; ``env.unwrapped.action_for(u)`` gives the action of an output), written to
``loop1.out`` with the loop in manual; the flow loop below it follows as in the cascade. The
observation is the paper's last ``history`` observations o_t = (de, dt e, -d2yf, dt (u_hat - u),
u_prev) (``hc900.pid_law.features``, PV and setpoint in % of the transmitter's range), the
oldest first, flattened to one vector of ``history * 5``, each feature over its full range
(``FEATURE_RANGE``: 100 % for the first two and the last, 200 % for the second difference, the
dt's in seconds) and clipped to [-1, 1]. The reward is minus a cost of the paper by name
(default ``abs_du2``: |e| + w du^2 with w = ``du2_weight``, e in cm, du in %). An episode is one
setpoint step held ``hold_s`` plant seconds, then truncated; the setpoint comes from
``reset(options={"setpoint": ...})`` or is drawn from the paper's (60, 63, 65 cm), other than
the one in force.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hc900 import LEVEL, pid_law
from hc900.pid_law import PidState
from hc900.sample import LevelSample
from rl_agent.rewards import DU2_WEIGHT
from tanklab.envs.base import Act, Obs, PlcEnv, named_cost
from tanklab.envs.session import PlcSession

PAPER_SETPOINTS = (60.0, 63.0, 65.0)
# each feature's full range in % (a PV and setpoint in 0-100 %, an output in 0-100 %), the
# products with dt per second of it: what maps it onto [-1, 1]
FEATURE_RANGE = (100.0, 100.0, 200.0, 100.0, 100.0)
DT_FEATURES = (False, True, False, True, False)


class LevelLoopEnv(PlcEnv):
    def __init__(
        self,
        host: str | None = None,
        port: int = 502,
        unit: int = 1,
        speed: str | float = "max",
        *,
        hold_s: float = 240.0,
        reward: str = "abs_du2",
        du2_weight: float = DU2_WEIGHT,
        setpoints: tuple[float, ...] = PAPER_SETPOINTS,
        history: int = 10,
        noise_cm: float | None = None,
        timeout_s: float = 5.0,
    ) -> None:
        self._cost = named_cost(reward, du2_weight)
        if not hold_s > 0:
            raise ValueError(f"hold_s: must be > 0 plant seconds, not {hold_s}")
        if history < 1:
            raise ValueError(f"history: must be at least 1, not {history}")
        if len(setpoints) < 2:
            raise ValueError("setpoints: at least two, so that each episode is a step")
        self.hold_s, self.reward_name, self.setpoints = hold_s, reward, tuple(setpoints)
        self.history = history
        self._connect(host, port, unit, speed, noise_cm, timeout_s)
        lim = self.session.read(LEVEL["out_lo"], LEVEL["out_hi"])
        self.u_lo, self.u_hi = lim[LEVEL["out_lo"]], lim[LEVEL["out_hi"]]
        self.span = self.session.tags.map.pv_span("loop1")
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        n = len(pid_law.Features._fields)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(history * n,), dtype=np.float32)
        dt = self.session.timing.dt
        self._feature_scale = np.array(
            [
                1.0 / (r * (dt if t else 1.0))
                for r, t in zip(FEATURE_RANGE, DT_FEATURES, strict=True)
            ],
            dtype=np.float32,
        )
        self.steps = max(1, round(hold_s / dt))
        self._obs = np.zeros((history, n), dtype=np.float32)
        self._state: PidState | None = None
        self._sp = 0.0
        self._t = 0
        self._was_auto: float | None = None

    def action_for(self, u: float) -> Act:
        """The action that asks for output ``u`` (%)."""
        span = self.u_hi - self.u_lo
        a = 2.0 * (u - self.u_lo) / span - 1.0 if span > 0 else 0.0
        return np.array([min(max(a, -1.0), 1.0)], dtype=np.float32)

    def output_of(self, action: Act) -> float:
        """The output (%) an action asks for, within the loop's limits."""
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        return self.u_lo + (a + 1.0) / 2.0 * (self.u_hi - self.u_lo)

    def _observed(self) -> Obs:
        out: Obs = np.clip(self._obs * self._feature_scale, -1.0, 1.0).reshape(-1)
        return out

    def _pct(self, cm: float) -> float:
        return float(pid_law.percent(cm, self.span))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.session.seed(seed)
        if self._was_auto is None:
            self._was_auto = float(self.session.current().auto)
        # manual (u is the agent's), the rig at rest where the PLC can: one sample like that
        rigged = self.session.reset_rig({LEVEL["auto"]: 0.0})
        now = self.session.next_sample()
        if options and "setpoint" in options:
            sp = float(options["setpoint"])
        else:
            others = [s for s in self.setpoints if abs(s - now.pv) > 0.5] or list(self.setpoints)
            sp = float(self.np_random.choice(others))
        self.session.write({LEVEL["wsp"]: sp})  # in force from the first step's scans
        self._sp = sp
        self._t = 0
        y = self._pct(now.pv)
        self._state = pid_law.initial_state(y, self._pct(sp), now.out)
        self._obs[:] = 0.0
        return self._observed(), {**self._info(now), "rig_reset": rigged}

    def step(self, action: Act) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        u = self.output_of(action)
        u_prev = self._state.u
        self.session.write({LEVEL["out"]: u})
        s = self.session.next_sample()
        y, y_sp = self._pct(s.pv), self._pct(self._sp)
        dt, tf = self.session.timing.dt, self.session.timing.tf
        f, _ = pid_law.features(self._state, y, y_sp, dt, tf)
        self._state = pid_law.track(self._state, y, y_sp, s.out, dt, tf)
        self._obs = np.roll(self._obs, -1, axis=0)
        self._obs[-1] = np.asarray(f, dtype=np.float32)
        e = self._sp - s.pv
        cost = float(self._cost(np.asarray([e]), np.asarray([s.out - u_prev]))[0])
        self._t += 1
        return self._observed(), -cost, False, self._t >= self.steps, self._info(s)

    def _info(self, s: LevelSample) -> dict[str, Any]:
        return {
            "pv_cm": s.pv,
            "sp_cm": self._sp,
            "u_pct": s.out,
            "t": self._t,
        }  # no scan: it goes on

    def _leave(self, session: PlcSession) -> None:
        if self._was_auto:  # a PLC of others goes back to automatic
            session.write({LEVEL["auto"]: self._was_auto})
