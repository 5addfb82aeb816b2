"""Stable-Baselines3 as the tuner, on ``TankFamily-v0``: it learns to tune tanks it never saw.

    pip install -e '.[sb3]'     # stable-baselines3 (make setup installs it)
    python examples/sb3_tune_family.py [--algo td3|sac] [--timesteps 6000] [--every 1000]

One step of the environment is one training episode of a tank of the family (the batched
simulator, in process: no socket), its action the (kp, ki, kd) to run it with on a log scale in
[-1, 1]^3, its observation the last episode's metrics and the gains in force. The paper's budget
is 15 episodes a tank, then the next tank. Every ``--every`` steps the policy is evaluated on
the held-out tanks (``tanks="heldout"``, never trained on): the return of their 15 episodes,
mean over the tanks, against holding each tank's starting gains (the paper's kp = 4 start,
scaled by the tank's gain) for the same 15 episodes. The curve is printed as it goes; the exit
status is 1 if the trained policy ends no better than the starting gains.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise

import tanklab.envs  # noqa: F401 - registers the environments
from tanklab.envs.family import TankFamilyVectorEnv, start_gains
from twotank import family

EPISODES = 15  # the paper's budget of training episodes per tank
HOLD_S = 240.0


def heldout_return(policy: object, n_tanks: int, seed: int = 1000) -> float:
    """Mean over ``n_tanks`` held-out tanks of their 15 episodes' return under ``policy``
    (a function of the batch of observations, or None: each tank's starting gains held)."""
    env = TankFamilyVectorEnv(n_tanks, tanks="heldout", episodes=EPISODES, hold_s=HOLD_S)
    obs, _ = env.reset(seed=seed)
    held = np.stack(
        [env.action_for(g.kp, g.ki, g.kd) for g in (start_gains(t) for t in env.task.tanks)]
    )
    total = np.zeros(n_tanks)
    for _ in range(EPISODES):
        act: npt.NDArray[np.float32] = held if policy is None else policy(obs)  # type: ignore[operator]
        obs, r, *_ = env.step(act)
        total += r
    env.close()
    return float(np.mean(total))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", choices=("td3", "sac"), default="td3")
    ap.add_argument("--timesteps", type=int, default=6000, help="training episodes in all")
    ap.add_argument("--every", type=int, default=1000, help="evaluate every this many steps")
    ap.add_argument("--tanks", type=int, default=len(family.heldout()), help="held-out tanks")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.timesteps < 1 or args.every < 1:
        ap.error("--timesteps and --every: at least 1")
    if not 1 <= args.tanks <= len(family.heldout()):
        ap.error(f"--tanks: 1 to {len(family.heldout())}")
    # networks this small run faster on one thread (6,000 steps: 29 s against 32 s on two, the
    # same numbers), and leave the other core to whatever runs beside
    torch.set_num_threads(1)
    env = Monitor(gym.make("tanklab.envs:TankFamily-v0", episodes=EPISODES, hold_s=HOLD_S))
    # one gradient step per environment step (an episode of a tank is cheap here: a few ms),
    # small networks: the task is 9 numbers in, 3 out
    common = {"learning_starts": 2 * EPISODES, "train_freq": 1, "gradient_steps": 1,
              "batch_size": 128, "seed": args.seed, "verbose": 0,
              "policy_kwargs": {"net_arch": [64, 64]}}  # fmt: skip
    if args.algo == "td3":
        noise = NormalActionNoise(np.zeros(3), 0.2 * np.ones(3))  # of the [-1, 1] scale
        model: TD3 | SAC = TD3("MlpPolicy", env, action_noise=noise, **common)
    else:
        model = SAC("MlpPolicy", env, **common)

    def act(obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        return model.predict(obs, deterministic=True)[0]

    start = heldout_return(None, args.tanks)
    print(f"held-out tanks ({args.tanks}), return of 15 episodes; starting gains held: {start:.1f}")
    t0, done = time.monotonic(), 0
    print(f"{args.algo.upper()} after {done:5d} steps: {heldout_return(act, args.tanks):8.1f}")
    while done < args.timesteps:
        n = min(args.every, args.timesteps - done)
        model.learn(total_timesteps=n, reset_num_timesteps=False)
        done += n
        print(f"{args.algo.upper()} after {done:5d} steps: {heldout_return(act, args.tanks):8.1f}"
              f"   ({time.monotonic() - t0:.0f} s)", flush=True)  # fmt: skip
    last = heldout_return(act, args.tanks)
    verdict = "better" if last > start else "not better"
    print(f"{verdict} than the starting gains: {last:.1f} against {start:.1f}")
    env.close()
    return 0 if last > start else 1  # a run that learned nothing says so in its exit status


if __name__ == "__main__":
    raise SystemExit(main())
