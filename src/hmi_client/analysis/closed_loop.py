"""The setpoint-step response of the loop the PLC runs, against the FOPDT model, in time.

The companion of :mod:`hmi_client.analysis.sensitivity` (which judges the same loop in
frequency): the paper's incremental PID, as :func:`hc900.pid_law.step` computes it, sampled
every ``dt`` behind the zero-order hold, driving K e^{-theta s} / (tau s + 1). Over one sample
the held input reaches the plant ``theta`` late, so with theta = n dt + f the exact discrete
plant is

    x_{k+1} = a x_k + K (1 - a / a_f) u_{k-n} + K (a / a_f - a) u_{k-n-1},
    a = e^{-dt/tau},  a_f = e^{-f/tau}.

The loop is linear (no output limits), so the response to a 1 % step is every step's shape;
its overshoot is what the loop's fitted model predicts the rig's would be. Measured against the
rig on 13 tunings from the paper's starts to the best PID, with the paper's model: within 2
points of % OS for 8, within 3.5 for all (high for the ones with derivative). The model a step
test fits (theta 1.3 s longer) over-predicts more: 15 % for a best PID the rig overshoots by 7.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from hc900 import pid_law

F64 = npt.NDArray[np.float64]


def step_response(
    *,
    kp: float,
    ki: float,
    kd: float,
    k: float,
    tau: float,
    theta: float,
    dt: float = 1.0,
    tf: float = 0.1,
    horizon_s: float = 600.0,
) -> F64:
    """PV (% of the step) at each sample for ``horizon_s`` after a setpoint step, the loop at
    rest before it; sample 0 is the last one before the step."""
    if dt <= 0 or tau <= 0 or theta < 0 or horizon_s < dt:
        raise ValueError("dt and tau must be > 0, theta >= 0 and horizon_s >= dt")
    n = int(theta // dt)
    a = math.exp(-dt / tau)
    af = math.exp(-(theta - n * dt) / tau)
    b0, b1 = k * (1.0 - a / af), k * (a / af - a)
    gains = pid_law.LoopGains(kp, ki, kd, 0.0, tf)
    steps = int(horizon_s / dt)
    held = [0.0] * (n + 2)  # u_{k-n-1} .. u_k, the output deviations still on their way
    state = pid_law.initial_state(0.0, 0.0, 0.0)
    x = 0.0
    y = np.empty(steps + 1)
    y[0] = 0.0
    for i in range(1, steps + 1):
        state, u = pid_law.step(state, x, 100.0, gains, dt, -math.inf, math.inf)
        held.append(u)
        del held[0]
        x = a * x + b0 * held[1] + b1 * held[0]
        y[i] = x
    return y


def overshoot_pct(y: F64) -> float:
    """% overshoot of a response to a step of 100 (as :func:`step_response` gives)."""
    return max(0.0, float(np.max(y)) - 100.0)
