"""The rig's own frequency response, in process: what a live sensitivity test is checked
against, and what ``bench.rig_ms`` compares the models' Ms with.

:func:`process_response` identifies the sampled process the level loop sees (its output, % of
the flow span, to the measured level, % of the level span) by a sine test on the soft-PLC's own
scan (``twotank.cascade.scan``: the nonlinear two tanks, the flow loop as configured, the level
loop in manual with its output a small sine about the operating point, no noise), the response
taken from whole periods after the transient. With the controller's response
(``loopmath.sensitivity.controller_response``), S = 1 / (1 + C P) on the rig itself.
"""

from __future__ import annotations

import math

import numpy as np

from plc_emulator.config import EmulatorConfig
from plc_emulator.scan import ScanEngine
from twotank import cascade

SETTLE_S = 900.0  # a few of the process's 300 s lags
MIN_TEST_S = 600.0


def process_response(w: float, amp: float = 0.5, cfg: EmulatorConfig | None = None) -> complex:
    """P(e^{jwT}) at ``w`` rad/s: the level (% of span) per % of the level loop's output, on
    the soft-PLC configured by ``cfg`` (default: the paper's rig, noise-free)."""
    eng = ScanEngine(cfg or EmulatorConfig(seed=0, noise_cm=0.0))
    settings, state, dt = eng._read_settings(), eng.state, eng.dt
    level = settings.level
    every = level.every
    u0 = state.level.out
    periods = max(3, math.ceil(MIN_TEST_S * w / (2 * math.pi)))
    test_s = periods * 2 * math.pi / w
    n_scans = round((SETTLE_S + test_s) / dt)
    t_s, y, u = [], [], []
    s = settings
    for k in range(n_scans):
        t = k * dt
        if k % every == 0:
            out = u0 + amp * math.sin(w * t)
            s = settings._replace(level=level._replace(auto=False, manual_out=out))
            if SETTLE_S <= t < SETTLE_S + test_s:
                t_s.append(t)
                y.append(state.plant.meas_cm * 100.0 / (level.pv_hi - level.pv_lo))
                u.append(out)
        state = cascade.scan(state, s, dt, eng.cfg.plant)
    ts, ys, us = np.array(t_s), np.array(y), np.array(u)
    e = np.exp(-1j * w * ts)
    return complex(np.sum((ys - ys.mean()) * e) / np.sum((us - us.mean()) * e))


CONDITIONS = ("nominal", "valve50", "flowkp50")  # the paper's, as loopmath.robust names them
GRID = (0.004, 0.6, 28)  # rad/s from, to, points: the rig's crossovers lie within


def condition_config(condition: str) -> EmulatorConfig:
    """The paper's rig, noise-free, under ``condition``: as found, the outflow valve at 50 %, or
    the flow loop's Gain halved (Reset and Rate as they are: every flow gain halved)."""
    cfg = EmulatorConfig(seed=0, noise_cm=0.0)
    if condition == "nominal":
        return cfg
    if condition == "valve50":  # at rest at the same level with the valve half shut
        return EmulatorConfig(seed=0, noise_cm=0.0, valve_pct=50.0)
    if condition == "flowkp50":
        f = cfg.flow
        half = f.model_copy(update={"kp": f.kp / 2, "ki": f.ki / 2, "kd": f.kd / 2})
        return EmulatorConfig(seed=0, noise_cm=0.0, flow=half)
    raise ValueError(f"condition: one of {', '.join(CONDITIONS)}, not {condition!r}")


def rig_responses(condition: str, amp: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The rig's sampled process on ``GRID`` under ``condition``: (w, P(e^{jwT}))."""
    lo, hi, n = GRID
    ws = np.logspace(math.log10(lo), math.log10(hi), n)
    cfg = condition_config(condition)
    return ws, np.array([process_response(float(w), amp, cfg) for w in ws])
