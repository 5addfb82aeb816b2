"""Gymnasium environment steps per second, every step over Modbus/TCP to a soft-PLC in lockstep.

    python -m bench.envs [--steps 1500] [--envs 4] [--repeats 3]

One ``LevelLoop-v0`` (its own soft-PLC at speed max) against ``gymnasium.vector.AsyncVectorEnv``
with ``--envs`` of them (each its own soft-PLC, each in its own process), in this process.
Printed: the median steps per second of each, and the vector's ratio to the single one.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import tanklab.envs  # noqa: F401 - registers the environments
from bench.common import median

ENV = "tanklab.envs:LevelLoop-v0"
HOLD_S = 1e6  # no truncation inside a measurement


def single(steps: int) -> float:
    env = gym.make(ENV, hold_s=HOLD_S)
    try:
        env.reset(seed=0)
        a = np.array([0.0], dtype=np.float32)  # the middle of the output range, 50 %
        t = time.perf_counter()
        for _ in range(steps):
            env.step(a)
        return steps / (time.perf_counter() - t)
    finally:
        env.close()


def vector(n: int, steps: int) -> float:
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(ENV, hold_s=HOLD_S)] * n)
    try:
        envs.reset(seed=list(range(n)))
        a = np.zeros((n, 1), dtype=np.float32)  # 50 %
        t = time.perf_counter()
        for _ in range(steps):
            envs.step(a)
        return n * steps / (time.perf_counter() - t)
    finally:
        envs.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    one = [single(args.steps) for _ in range(args.repeats)]
    many = [vector(args.envs, args.steps) for _ in range(args.repeats)]
    print(f"bench envs: {ENV}, {args.steps} steps, median of {args.repeats}")
    print(
        f"  1 environment:                   {median(one):8.1f} steps/s  {[round(x) for x in one]}"
    )
    print(f"  AsyncVectorEnv, {args.envs} environments: {median(many):8.1f} steps/s  "
          f"{[round(x) for x in many]}")  # fmt: skip
    print(f"  vector / single: {median(many) / median(one):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
