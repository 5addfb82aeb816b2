"""``TankFamily-v0``: PID tuning over the family of tanks, in process (the fast path).

The same task as ``PidTuning-v0`` (the agent is the tuner; one step is one training episode),
on tanks drawn from the family (``twotank.family``) and simulated by the batched simulator
(``twotank.batch``: the soft-PLC's own scan, on arrays; tests/twotank/test_batch.py ties it to
the soft-PLC over Modbus). No socket, no PLC: thousands of episodes a minute, for research that
wants many tanks and many seeds. The Modbus environments stay the path to a real controller.

    env = gym.make_vec("tanklab.envs:TankFamily-v0", num_envs=64)  # 64 tanks in one batch
    env = gym.make("tanklab.envs:TankFamily-v0")                    # one tank

Each environment is one tank. ``reset(seed=...)`` draws the tanks (``tanks="train"``: training
members of the family, seeded; ``"heldout"``: the held-out split in order; or a list of
:class:`~twotank.tank.Tank`), puts each at rest at its operating level with the starting
gains (the paper's ``init_kp`` start scaled by 3.44 / K of the tank, K its linearised gain in %
per %, or ``options={"gains": [(kp, ki, kd), ...]}``, in gains) and settles it for ``settle_s``.
An action, in [-1, 1]^3, asks for (kp, ki [1/s], kd [s]) per tank on a log scale between
``BOUNDS`` (``tanklab.envs.scale``; ``env.unwrapped.action_for(kp, ki, kd)`` gives the action of
a tuning), held as a PLC would hold it; the episode then holds the tank's next training
setpoint (its 65 <-> 60 cm equivalents) for ``hold_s`` plant seconds. The observation is that
response's metrics and the gains in force, bounded and 1-D, as in ``PidTuning-v0``; the reward
is minus the mean of the cost over the episode, with the error in % of the tank's span (on the
paper's rig, cm). The tank itself is not observed: an agent has to tell tanks apart from their
responses. ``info["tank"]`` names each tank's parameters for
whoever may see them (a critic with privileged information). After ``episodes`` steps every
tank is truncated and, on the next step, reset (gymnasium's next-step autoreset).
``info["episodes_done"]`` counts the tuning episodes since the reset: ``info["episode"]`` is
what Gymnasium's ``RecordEpisodeStatistics`` and Stable-Baselines3's ``Monitor`` put the
episode's return in, and an integer there stopped SB3's logger.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from hc900 import Tuning
from loopmath.oracle import feasible_gains
from rl_agent.rewards import DU2_WEIGHT
from tanklab.envs.base import RESPONSE, check_schedule, named_cost, response_features
from tanklab.envs.scale import GainScale, squash, tuning_obs_space
from twotank import family
from twotank.batch import LEVEL_DT_S, Batch
from twotank.family import scaled_start
from twotank.tank import Tank

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
# Gains any member's PLC may be given: wide enough for every tank of the family's best PID.
BOUNDS = {"kp": (0.05, 100.0), "ki": (1e-5, 1.0), "kd": (0.0, 300.0)}
def start_gains(tank: Tank, init_kp: float = 4.0) -> Tuning:
    """:func:`~twotank.family.scaled_start` with the tank's linearised gain."""
    return scaled_start(init_kp, tank.level_gain_pct())


class FamilyTuning:
    """The task on N tanks at once; both environments below are views of it."""

    def __init__(
        self,
        n: int,
        *,
        tanks: str | Sequence[Tank] = "train",
        episodes: int = 15,
        hold_s: float = 240.0,
        settle_s: float = 300.0,
        reward: str = "abs_du2",
        du2_weight: float = DU2_WEIGHT,
        init_kp: float = 4.0,
        noise: bool = True,
    ) -> None:
        if n < 1:
            raise ValueError(f"num_envs: at least 1, not {n}")
        check_schedule(episodes, hold_s, settle_s, min_hold_s=1.0)
        if isinstance(tanks, str) and tanks not in ("train", "heldout"):
            raise ValueError(f"tanks: 'train', 'heldout' or a list of tanks, not {tanks!r}")
        if not isinstance(tanks, str) and len(tanks) != n:
            raise ValueError(f"tanks: {len(tanks)} given for {n} environments")
        self.n, self.tanks_from = n, tanks
        self.episodes, self.hold_s, self.settle_s = episodes, hold_s, settle_s
        self.cost = named_cost(reward, du2_weight)
        self.init_kp, self.noise = init_kp, noise
        self.scale = GainScale.of(BOUNDS["kp"], BOUNDS["ki"], BOUNDS["kd"])
        self.lo = np.array([b[0] for b in BOUNDS.values()], dtype=np.float64)
        self.hi = np.array([b[1] for b in BOUNDS.values()], dtype=np.float64)
        self.tanks: list[Tank] = []
        self.batch: Batch | None = None
        self.gains: list[Tuning] = []
        self.i = 0

    def _draw(self, seed: int) -> list[Tank]:
        if self.tanks_from == "train":
            return family.sample(self.n, seed)
        if self.tanks_from == "heldout":
            held = family.heldout()
            return [held[k % len(held)] for k in range(self.n)]
        return list(self.tanks_from)  # type: ignore[arg-type]

    def reset(self, seed: int, gains: Sequence[Sequence[float]] | None) -> F32:
        self.tanks = self._draw(seed)
        if gains is None:
            self.gains = [start_gains(t, self.init_kp) for t in self.tanks]
        else:
            if len(gains) != self.n:
                raise ValueError(f"options['gains']: {len(gains)} tunings for {self.n} tanks")
            self.gains = [self._clipped(np.asarray(g, dtype=np.float64)) for g in gains]
        self.batch = Batch(self.tanks, self.gains, noise=self.noise, seed=seed)
        self.batch.run(self.settle_s)
        self.i = 0
        return self._obs(None)

    def _clipped(self, g: npt.ArrayLike) -> Tuning:
        x = np.clip(np.asarray(g, dtype=np.float64).reshape(-1), self.lo, self.hi)
        return feasible_gains(float(x[0]), float(x[1]), float(x[2]))

    def _held(self, a: npt.ArrayLike) -> Tuning:
        return self._clipped(self.scale.gains(a))

    def step(self, actions: npt.ArrayLike) -> tuple[F32, F64, list[dict[str, float]]]:
        assert self.batch is not None
        a = np.asarray(actions, dtype=np.float64).reshape(self.n, 3)
        self.gains = [self._held(row) for row in a]
        self.batch.set_gains(self.gains)
        sps = np.array([t.training_setpoints[self.i % 2] for t in self.tanks])
        last = self.batch.run(LEVEL_DT_S, record=True)  # the sample before the step
        self.batch.set_setpoint(sps)
        rec = self.batch.run(self.hold_s, record=True)
        assert last is not None
        assert rec is not None
        y = np.vstack([last.pv[-1:], rec.pv])
        u = np.vstack([last.out[-1:], rec.out])
        spans = np.array([t.span_cm for t in self.tanks])
        e_pct = (sps - y[1:]) * 100.0 / spans
        costs = np.mean(self.cost(e_pct, np.diff(u, axis=0)), axis=0)
        metrics = [
            response_features(y[:, k], float(sps[k]), u[:, k], LEVEL_DT_S, self.hold_s)
            for k in range(self.n)
        ]
        self.i += 1
        return self._obs(metrics), -np.asarray(costs, dtype=np.float64), metrics

    def _obs(self, metrics: list[dict[str, float]] | None) -> F32:
        rows = []
        for k, g in enumerate(self.gains):
            resp = [metrics[k][f] for f in RESPONSE] if metrics else [0.0] * len(RESPONSE)
            rows.append([*squash(resp), *self.scale.of_tuning(g)])
        return np.asarray(rows, dtype=np.float32)

    def info(self, k: int) -> dict[str, Any]:
        return {"tank": self.tanks[k].model_dump(), "gains": self.gains[k].model_dump(),
                "episodes_done": self.i}  # fmt: skip


def _obs_space() -> spaces.Box[np.float32]:
    return tuning_obs_space(len(RESPONSE))


def _act_space(task: FamilyTuning) -> spaces.Box[np.float32]:
    return spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)


class TankFamilyEnv(gym.Env[F32, F32]):
    """One tank of the family (``gym.make``)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention

    def __init__(self, **kw: Any) -> None:
        self.task = FamilyTuning(1, **kw)
        self.observation_space = _obs_space()
        self.action_space = _act_space(self.task)
        self._ready = False

    def action_for(self, kp: float, ki: float, kd: float) -> F32:
        """The action that asks for these gains."""
        return self.task.scale.action(kp, ki, kd)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[F32, dict[str, Any]]:
        super().reset(seed=seed)
        draw = int(self.np_random.integers(2**31)) if seed is None else seed
        g = options.get("gains") if options else None
        obs = self.task.reset(draw, None if g is None else [g])
        self._ready = True
        return obs[0], self.task.info(0)

    def step(self, action: F32) -> tuple[F32, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise gym.error.ResetNeeded("call reset() before step()")
        obs, rew, metrics = self.task.step(np.asarray(action).reshape(1, 3))
        info = {**self.task.info(0), "metrics": metrics[0]}
        return obs[0], float(rew[0]), False, self.task.i >= self.task.episodes, info


class TankFamilyVectorEnv(VectorEnv[F32, F32, Any]):
    """``num_envs`` tanks of the family in one batch (``gym.make_vec``)."""

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(self, num_envs: int = 1, **kw: Any) -> None:
        self.task = FamilyTuning(num_envs, **kw)
        self.num_envs = num_envs
        self.single_observation_space = _obs_space()
        self.single_action_space = _act_space(self.task)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._autoreset = False
        self._ready = False
        self._seed = 0

    def action_for(self, kp: float, ki: float, kd: float) -> F32:
        """One tank's action that asks for these gains (tile it for the batch)."""
        return self.task.scale.action(kp, ki, kd)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[F32, dict[str, Any]]:
        if isinstance(seed, list):
            seed = seed[0]
        if seed is not None:
            self._seed = seed
        else:
            self._seed += 1
        g = options.get("gains") if options else None
        obs = self.task.reset(self._seed, g)
        self._autoreset, self._ready = False, True
        return obs, self._infos()

    def step(self, actions: F32) -> tuple[F32, Any, Any, Any, dict[str, Any]]:
        if not self._ready:
            raise gym.error.ResetNeeded("call reset() before step()")
        n = self.num_envs
        if self._autoreset:  # every tank ended last step: this step is their reset
            obs, infos = self.reset()
            return obs, np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), infos
        obs, rew, metrics = self.task.step(actions)
        done = self.task.i >= self.task.episodes
        self._autoreset = done
        infos = self._infos()
        infos["metrics"] = np.array(metrics, dtype=object)
        return obs, rew, np.zeros(n, dtype=bool), np.full(n, done), infos

    def _infos(self) -> dict[str, Any]:
        return {
            "tank": np.array([self.task.info(k)["tank"] for k in range(self.num_envs)], dtype=object),
            "gains": np.array([g.model_dump() for g in self.task.gains], dtype=object),
            "episodes_done": np.full(self.num_envs, self.task.i),
        }
