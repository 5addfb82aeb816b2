"""Benchmark: the batched simulator's speed, in plant seconds per wall second, for N = 1, 64 and
1024 tanks, beside the soft-PLC's scan engine in the same run (one core, 100 ms scans).

Each figure is the median of ``--repeats`` runs of ``--plant-s`` plant seconds per tank, the
tanks the family's training members (every member's own plant, dead time and spans), the level
loops closed on the paper's start and stepped at the start of each run. The ratio is against
the engine (``ScanEngine.advance``: the same scan with the register image around it). The
target is 1,000,000 plant-s per wall s at N = 1024.

Usage: python -m bench.batch_sim [--plant-s 60] [--repeats 5] [--sizes 1 64 1024]
"""

from __future__ import annotations

import argparse
import sys
import time

from bench.common import median, pin
from hc900 import paper_start
from plc_emulator.config import EmulatorConfig
from plc_emulator.scan import ScanEngine
from twotank import family
from twotank.batch import Batch

TARGET = 1_000_000.0


def engine_rate(plant_s: float) -> float:
    eng = ScanEngine(EmulatorConfig(seed=0))
    scans = round(plant_s / eng.dt)
    t = time.perf_counter()
    eng.advance(scans)
    return plant_s / (time.perf_counter() - t)


def batch_rate(n: int, plant_s: float) -> float:
    tanks = family.sample(n, seed=0)
    b = Batch(tanks, [paper_start(4.0)] * n, noise=True)
    b.set_setpoint([t.setpoint(5.0) for t in tanks])
    t = time.perf_counter()
    b.run(plant_s)
    return n * plant_s / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.batch_sim", description=__doc__.split("\n")[0])
    ap.add_argument("--plant-s", type=float, default=60.0, help="plant s per tank per run (default 60)")
    ap.add_argument("--repeats", type=int, default=5, help="runs per figure (default 5)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024], help="N (default 1 64 1024)")
    a = ap.parse_args(argv)
    pin(0)
    engine = median([engine_rate(a.plant_s) for _ in range(a.repeats)])
    print("bench: batched simulator, plant-s per wall s, one core, 100 ms scans "
          f"(median of {a.repeats} runs of {a.plant_s:g} plant s per tank)")  # fmt: skip
    print(f"  {'soft-PLC engine (one tank)':<30}{engine:>12,.0f}")
    for n in a.sizes:
        r = median([batch_rate(n, a.plant_s) for _ in range(a.repeats)])
        extra = f"  = {r / TARGET:.2f} of the 1,000,000 target" if n == 1024 else ""
        print(f"  {f'batch, N = {n}':<30}{r:>12,.0f}  = {r / engine:6.1f} x the engine{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
