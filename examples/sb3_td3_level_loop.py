"""Stable-Baselines3's TD3 as the level controller, on ``LevelLoop-v0`` through Modbus/TCP.

    pip install -e '.[sb3]'     # stable-baselines3 (make setup installs it)
    python examples/sb3_td3_level_loop.py [--timesteps 20000] [--host HOST --port 502]

Without ``--host`` the environment starts its own soft-PLC; every action is a write of
``loop1.out`` over Modbus and every observation a read of the PLC's latched sample. Prints the
mean episode reward of the trained policy against a policy that holds the output where the rig
rests (what an operator leaving it in manual gets).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise

import tanklab.envs  # noqa: F401 - registers the environments


def episode_reward(env: gym.Env, act: object, seed: int) -> float:  # type: ignore[type-arg]
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        a = act(obs)  # type: ignore[operator]
        obs, r, terminated, truncated, _ = env.step(a)
        total += float(r)
        done = terminated or truncated
    return total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=20_000)
    ap.add_argument("--hold-s", type=float, default=240.0, help="plant s per episode (one step)")
    ap.add_argument("--host", help="a PLC to use instead of starting a soft-PLC")
    ap.add_argument("--port", type=int, default=502)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    kw = {"host": args.host, "port": args.port} if args.host else {}
    env = gym.make("tanklab.envs:LevelLoop-v0", hold_s=args.hold_s, **kw)
    try:
        n = env.action_space.shape[0]  # type: ignore[index]
        noise = NormalActionNoise(np.zeros(n), 0.04 * np.ones(n))  # 2 % of the output's span
        model = TD3("MlpPolicy", env, action_noise=noise, learning_starts=100, seed=args.seed,
                    verbose=0)  # fmt: skip
        model.learn(total_timesteps=args.timesteps)
        trained = episode_reward(env, lambda o: model.predict(o, deterministic=True)[0], 1000)
        _, info = env.reset(seed=1000)
        rest = env.unwrapped.action_for(info["u_pct"])  # type: ignore[attr-defined]
        held = episode_reward(env, lambda o: rest, 1000)
        print(f"TD3 after {args.timesteps} steps: episode reward {trained:.1f}; "
              f"output held at rest: {held:.1f}")  # fmt: skip
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
