"""Benchmark 1: simulation speed of plant + both loops, in plant seconds per wall second.

Runs on one core. Measures the pure core (``cascade.scan``, what the target is about) and the
whole scan engine (register image, write latching, publishing), against the 5,000x target and
against a reference run in the same process: the same rig integrated scan by scan with scipy's
solve_ivp (what one would write first).
Usage: python bench/sim_speed.py [--plant-s 2000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
import time

from scipy.integrate import solve_ivp

from bench.common import median, pin
from plc_emulator.config import EmulatorConfig
from plc_emulator.scan import ScanEngine
from twotank import cascade, plant

TARGET = 5000.0


def core_rate(plant_s: float) -> float:
    eng = ScanEngine(EmulatorConfig(seed=0))
    state, settings, p, dt = eng.state, eng._settings, eng.cfg.plant, eng.dt
    settings = settings._replace(level=settings.level._replace(sp=65.0))
    n = int(plant_s / dt)
    t = time.perf_counter()
    for _ in range(n):
        state = cascade.scan(state, settings, dt, p)
    return plant_s / (time.perf_counter() - t)


def engine_rate(plant_s: float) -> float:
    eng = ScanEngine(EmulatorConfig(seed=0, noise_cm=0.1))
    n = int(plant_s / eng.dt)
    t = time.perf_counter()
    eng.advance(n)
    return plant_s / (time.perf_counter() - t)


def scipy_reference_rate(plant_s: float) -> float:
    """Same rig, but each scan's plant step done by solve_ivp (RK45)."""
    eng = ScanEngine(EmulatorConfig(seed=0))
    state, settings, p, dt = eng.state, eng._settings, eng.cfg.plant, eng.dt
    c = p.coeffs

    def scipy_step(
        x: plant.PlantState, u: plant.PlantInputs, dt: float, params: object
    ) -> plant.PlantState:
        sol = solve_ivp(
            lambda _t, y: plant.derivatives(tuple(y), u, c), (0.0, dt), list(x), rtol=1e-8
        )
        return plant.PlantState(*(float(v) for v in sol.y[:, -1]))

    original = plant.step
    plant.step = scipy_step  # type: ignore[assignment]
    try:
        n = int(plant_s / dt)
        t = time.perf_counter()
        for _ in range(n):
            state = cascade.scan(state, settings, dt, p)
        return plant_s / (time.perf_counter() - t)
    finally:
        plant.step = original


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--plant-s", type=float, default=2000.0)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    pin(0)
    ref = median([scipy_reference_rate(a.plant_s / 20) for _ in range(3)])
    core = median([core_rate(a.plant_s) for _ in range(a.repeats)])
    eng = median([engine_rate(a.plant_s) for _ in range(a.repeats)])
    print("bench 1: simulation speed, plant + both loops, one core, 100 ms scans")
    print(
        f"  pure core (cascade.scan)        {core:10.0f} x real time"
        f"  = {core / TARGET:5.2f} of the 5,000x target"
    )
    print(
        f"  scan engine (+ register image)  {eng:10.0f} x real time"
        f"  = {eng / TARGET:5.2f} of the target"
    )
    print(
        f"  baseline: solve_ivp per scan    {ref:10.0f} x real time"
        f";  core / baseline = {core / ref:.1f}"
    )
    return 0 if core >= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
