"""Benchmark: where the agent's training cost has its optimum, for each move-penalty weight.

The agent minimises sum |e| + w du^2 over its training episodes (60 <-> 65 cm); it is judged on
the evaluation's normalised IAE with the overshoot beside it. Their optima differ, and by how
much depends on w (``[agent] du2_weight``). For each weight this finds the exact optimum of the
training cost over (kp, ki, kd), then evaluates it over Modbus exactly as ``bench.agent`` judges
the agent (a held soft-PLC, seed 1, the paper's evaluation 60, 65, 60, 63 cm), beside the best
PID's tuning (``--best``). The ratio column is the optimum's evaluation IAE over the best PID's:
no agent that minimises that cost can do better than it, however well it learns.

The search runs the soft-PLC's own scan (``twotank.cascade.scan``, the same law and
plant, the default sensor noise, seeded) in process, faster than over Modbus; the cost is taken
on the level loop's 1 s samples, as the agent's replay takes it.

With ``--landscape KP,KI,KD ...`` it searches nothing: for each named tuning it prints its
training cost over the best PID's, for each weight, beside its evaluation IAE over the best
PID's. Where the first ratio is near 1 while the second is not, the cost cannot tell that tuning
from the best one, and neither can a critic that learns it.

Usage: python -m bench.objective [--weights 0.1 0.05 0.03 0.02 0.01] [--best KP,KI,KD]
       [--episodes 8] [--budget 120] [--jobs 2] [--landscape KP,KI,KD ...]
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from scipy.optimize import minimize

from bench.agent import reference
from hc900 import Tuning
from plc_emulator.config import NOISE_CM, EmulatorConfig, LoopConfig
from plc_emulator.scan import ScanEngine
from rl_agent.rewards import cost
from twotank import cascade

HOLD_S = 240.0
SETTLE_S = 300.0


def training_cost(
    gains: tuple[float, float, float], weight: float, episodes: int, seed: int = 0
) -> float:
    """sum over the training episodes (65, 60, 65, ... from rest at 60 cm) of |e| + w du^2 on the
    level loop's samples, e in cm and du in % (the agent's ``abs_du2`` cost)."""
    kp, ki, kd = gains
    cfg = EmulatorConfig(seed=seed, level=LoopConfig(kp=kp, ki=ki, kd=kd, dt_s=1.0, sp=60.0))
    eng = ScanEngine(cfg)
    settings, state, dt = eng._read_settings(), eng.state, eng.dt
    every = settings.level.every
    rng = random.Random(seed)
    total = 0.0
    u_prev = state.level.out
    for ep in range(-1, episodes):
        sp = 60.0 if ep < 0 or ep % 2 else 65.0
        s = settings._replace(level=settings.level._replace(sp=sp))
        for _ in range(round((SETTLE_S if ep < 0 else HOLD_S) / dt)):
            noise = rng.gauss(0.0, NOISE_CM)
            sampled = state.scan % every == 0
            state = cascade.scan(state, s, dt, cfg.plant, noise)
            if sampled and ep >= 0:
                e = np.array([sp - (state.plant.meas_cm + noise)])
                du = np.array([state.level.out - u_prev])
                total += float(cost("abs_du2", e, du, weight)[0])
            if sampled:
                u_prev = state.level.out
    return total


KD_MAX = 20.0  # s: twice the oracle's bound (its optimum sat at 10)


def gains_of(x: np.ndarray) -> tuple[float, float, float]:
    """The search's coordinates to gains: log kp, log ki, kd / 10 s (linear: kd = 0 is a
    tuning, and its effect is shallow), kd clipped to 0..KD_MAX."""
    return float(np.exp(x[0])), float(np.exp(x[1])), float(np.clip(10.0 * x[2], 0.0, KD_MAX))


def optimum(job: dict[str, Any]) -> dict[str, Any]:
    """The training cost's minimum over (kp, ki, kd), by Nelder-Mead from the best PI region's
    edge (kp 4.8, ki 0.014, kd 1 s), with a simplex wide enough to feel kd."""
    w, episodes, budget = job["weight"], job["episodes"], job["budget"]
    t0 = time.perf_counter()
    x0 = np.array([np.log(4.8), np.log(0.014), 0.1])
    simplex = x0 + np.array([[0, 0, 0], [0.25, 0, 0], [0, 0.35, 0], [0, 0, 0.5]])

    def f(x: np.ndarray) -> float:
        return training_cost(gains_of(x), w, episodes)

    r = minimize(
        f, x0, method="Nelder-Mead",
        options={"maxfev": budget, "xatol": 0.005, "fatol": 0.2, "initial_simplex": simplex},
    )  # fmt: skip
    kp, ki, kd = gains_of(r.x)
    return {"weight": w, "kp": kp, "ki": ki, "kd": kd, "cost": float(r.fun),
            "evals": int(r.nfev), "s": time.perf_counter() - t0}  # fmt: skip


def landscape(
    best: tuple[float, float, float],
    others: list[tuple[float, float, float]],
    weights: list[float],
    episodes: int,
) -> None:
    """Print each tuning's training cost over the best PID's for each weight, and its evaluation
    IAE over the best PID's."""
    tunings = [best, *others]
    ev = reference(
        None, {str(i): Tuning(kp=g[0], ki=g[1], kd=g[2]) for i, g in enumerate(tunings)}
    )
    print(f"bench objective: training cost over {episodes} episodes against the evaluation IAE,")
    print("  each as a ratio to the best PID's")
    print(
        "  | kp, ki, kd | " + " | ".join(f"cost w {w:g}" for w in weights) + " | evaluation IAE |"
    )
    costs = {w: [training_cost(g, w, episodes) for g in tunings] for w in weights}
    for i, g in enumerate(tunings):
        cells = " | ".join(f"{costs[w][i] / costs[w][0]:.3f}" for w in weights)
        iae = ev[str(i)]["iae"] / ev["0"]["iae"]
        name = f"{g[0]:g}, {g[1]:g}, {g[2]:g}" + (" (best)" if i == 0 else "")
        print(f"  | {name} | {cells} | {iae:.3f} ({ev[str(i)]['iae']:.2f}) |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--weights", type=float, nargs="+", default=[0.1, 0.05, 0.03, 0.02, 0.01])
    ap.add_argument("--best", default="5.8842,0.016546,10.0", help="kp,ki,kd of the best PID")
    ap.add_argument("--episodes", type=int, default=8, help="training episodes in the cost")
    ap.add_argument("--budget", type=int, default=120, help="cost evaluations per weight")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--landscape", nargs="+", metavar="KP,KI,KD", help="tunings to compare with the best PID"
    )
    a = ap.parse_args(argv)
    if any(w < 0 for w in a.weights):
        ap.error("--weights: each must be >= 0")

    def tuning(flag: str, text: str) -> tuple[float, float, float]:
        try:
            kp, ki, kd = (float(x) for x in text.split(","))
        except ValueError:
            ap.error(f"{flag}: three numbers kp,ki,kd, not {text!r}")
        return kp, ki, kd

    kp, ki, kd = tuning("--best", a.best)
    if a.landscape:
        others = [tuning("--landscape", t) for t in a.landscape]
        landscape((kp, ki, kd), others, a.weights, a.episodes)
        return 0
    jobs = [{"weight": w, "episodes": a.episodes, "budget": a.budget} for w in a.weights]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        opts = list(pool.map(optimum, jobs))
    gains = {"best": Tuning(kp=kp, ki=ki, kd=kd)}
    gains.update({f"w{o['weight']:g}": Tuning(kp=o["kp"], ki=o["ki"], kd=o["kd"]) for o in opts})
    ev = reference(None, gains)  # bench.agent's reference rig: held, seeded 1
    best = ev["best"]
    print(f"bench objective: the optimum of sum |e| + w du^2 over {a.episodes} training episodes")
    print(
        f"  best PID kp {kp:g} ki {ki:g} kd {kd:g}: IAE {best['iae']:.2f}, %OS {best['os_pct']:.1f}"
    )
    print("  | w | optimum kp, ki, kd | its evaluation IAE, ISE, %OS | x best | search |")
    for o in opts:
        m = ev[f"w{o['weight']:g}"]
        print(
            f"  | {o['weight']:g} | {o['kp']:.2f}, {o['ki']:.4f}, {o['kd']:.3f} "
            f"| {m['iae']:.2f}, {m['ise']:.2f}, {m['os_pct']:.1f} | {m['iae'] / best['iae']:.3f} "
            f"| {o['evals']} runs, {o['s']:.0f} s |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
