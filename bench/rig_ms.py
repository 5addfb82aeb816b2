"""Benchmark: the rig's own Ms for a tuning, beside the models' that the agent may be checked on.

The agent writes only tunings with Ms <= ``max_ms`` against a model: by default the soft-PLC's
step test's fit with a second lag (Ms <= 1.6), in ``tanklab reproduce`` the one its own step
test fits, in ``examples/agent-e1.toml`` and ``agent-pw4.toml`` the paper's FOPDT model. This
measures what those models stand for.
It identifies the sampled process the level loop sees by sine tests on the soft-PLC's own scan
(``plc_emulator.frequency.process_response``), one frequency at a time. Then, for each
tuning, L = C(e^{jwT}) P(e^{jwT}) on that grid (C from ``loopmath.sensitivity``) and
Ms = max |1 / (1 + L)|, beside each model's Ms on the same grid.

Usage: python -m bench.rig_ms [--gains KP,KI,KD ...] [--model K,TAU,THETA[,TAU2] ...] [--points 28]
       [--amp 0.5]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import numpy.typing as npt

from loopmath.sensitivity import (
    controller_response,
    loop_response,
    max_sensitivity,
    peak_sensitivity,
)
from plc_emulator.frequency import process_response
from rl_agent.config import RIG_MODEL

F64 = npt.NDArray[np.float64]

PAPER_MODEL = (3.44, 301.19, 9.21)
# the model `tanklab reproduce`'s step test fitted on this rig (results.json, seed 0)
FITTED_MODEL = (3.395861, 301.0863, 10.484396)
# the same step test's model with a second lag (loopmath.fopdt.fit_sopdt; the
# soft-PLC's step test noise-free, in process): the agent's default, as K, tau, theta, tau2
SECOND_LAG_MODEL = (RIG_MODEL.k, RIG_MODEL.tau, RIG_MODEL.theta, RIG_MODEL.tau2)
# the best PID (bench.agent's --best), the study's oracle, RL's study runs, SIMC Tc = 20
GAINS = (
    (6.958, 0.018575, 20.0),
    (7.1166, 0.00249, 20.0),
    (6.281, 0.0093, 7.91),
    (5.77, 0.00306, 0.0),
    (2.908, 0.02385, 0.0),
)
def parse_triple(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: three numbers, comma-separated")
    return parts[0], parts[1], parts[2]


def parse_model(text: str) -> tuple[float, ...]:
    parts = tuple(float(x) for x in text.split(","))
    if len(parts) not in (3, 4):
        raise argparse.ArgumentTypeError(f"{text!r}: K,TAU,THETA or K,TAU,THETA,TAU2")
    return parts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--gains", type=parse_triple, action="append", help="KP,KI,KD (repeatable)")
    ap.add_argument(
        "--model", type=parse_model, action="append", help="K,TAU,THETA[,TAU2] (repeatable)"
    )
    ap.add_argument("--points", type=int, default=28, help="frequencies, 0.004-0.6 rad/s")
    ap.add_argument("--amp", type=float, default=0.5, help="sine amplitude, % of output")
    a = ap.parse_args(argv)
    if a.points < 2 or not 0 < a.amp <= 5:
        ap.error("--points must be >= 2 and --amp in (0, 5] %")
    models = a.model or [PAPER_MODEL, FITTED_MODEL, SECOND_LAG_MODEL]
    gains = a.gains or list(GAINS)
    ws: F64 = np.logspace(math.log10(0.004), math.log10(0.6), a.points)
    t0 = time.perf_counter()
    p = np.array([process_response(float(w), a.amp) for w in ws])
    print(f"bench rig_ms: the rig's sampled process at {a.points} frequencies "
          f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    k, tau, th = PAPER_MODEL
    print("  w rad/s   rig |P|  phase deg   paper FOPDT |P|  phase deg")
    for i in range(0, len(ws), max(1, len(ws) // 8)):
        w = ws[i : i + 1]
        # the model's process response: its L over the controller's C, for a unit P-controller
        g = loop_response(w, kp=1.0, ki=0.0, kd=0.0, tf=0.0, dt=1.0, k=k, tau=tau, theta=th)
        g = g / controller_response(w, kp=1.0, ki=0.0, kd=0.0, tf=0.0, dt=1.0)
        print(f"  {w[0]:7.4f}   {abs(p[i]):7.4f}  {math.degrees(np.angle(p[i])):8.1f}"
              f"   {abs(g[0]):15.4f}  {math.degrees(np.angle(g[0])):8.1f}")  # fmt: skip
    for i, m in enumerate(models, 1):
        lag = f", tau2 {m[3]:g} s" if len(m) > 3 else ""
        print(f"  model {i}: K {m[0]:g}, tau {m[1]:g} s, theta {m[2]:g} s{lag}")
    heads = "".join(f"  model {i} Ms" for i in range(1, len(models) + 1))
    print(f"  {'kp':>8} {'ki':>9} {'kd':>7}  rig Ms{heads}")
    for kp, ki, kd in gains:
        c = controller_response(ws, kp=kp, ki=ki, kd=kd, tf=0.1, dt=1.0)
        on = [
            max_sensitivity(
                kp=kp, ki=ki, kd=kd, k=m[0], tau=m[1], theta=m[2], tau2=(*m, 0.0)[3], w=ws
            )
            for m in models
        ]
        cols = "".join(f"  {x:10.3f}" for x in on)
        print(f"  {kp:8.4f} {ki:9.5f} {kd:7.3f}  {peak_sensitivity(c * p):6.3f}{cols}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
