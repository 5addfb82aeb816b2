"""The setpoint-step response of the loop the PLC runs, against the FOPDT model, in time.

The companion of :mod:`loopmath.sensitivity` (which judges the same loop in
frequency): the paper's incremental PID, as :func:`hc900.pid_law.step` computes it, sampled
every ``dt`` behind the zero-order hold, driving K e^{-theta s} / (tau s + 1). Over one sample
the held input reaches the plant ``theta`` late, so with theta = n dt + f the exact discrete
plant is

    x_{k+1} = a x_k + K (1 - a / a_f) u_{k-n} + K (a / a_f - a) u_{k-n-1},
    a = e^{-dt/tau},  a_f = e^{-f/tau}.

With a second lag (``tau2`` > 0) the plant is K e^{-theta s} / ((tau s + 1)(tau2 s + 1)) and the
same split of the sample gives x_{k+1} = Phi x_k + e^{A (dt - f)} Gamma(f) u_{k-n-1} +
Gamma(dt - f) u_{k-n}, with Phi = e^{A dt} and Gamma(h) = int_0^h e^{A s} ds B.

Without output limits (``u_range``) the loop is linear, so the response to a 1 % step is every
step's shape; its overshoot is what the loop's fitted model predicts the rig's would be. With
them, the shape is the one of a step of the size they are scaled for. Measured against the
rig on 13 tunings from the paper's starts to the best PID, with the paper's model: within 2
points of % OS for 8, within 3.5 for all (high for the ones with derivative). The model a step
test fits (theta 1.3 s longer) over-predicts more: 15 % for a best PID the rig overshoots by 7.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy.linalg import expm

from loopmath import sampled

F64 = npt.NDArray[np.float64]


def step_response(
    *,
    kp: float,
    ki: float,
    kd: float,
    k: float,
    tau: float,
    theta: float,
    tau2: float = 0.0,
    dt: float = 1.0,
    tf: float = 0.1,
    horizon_s: float = 600.0,
    u_range: float = math.inf,
    ktau: float = 0.1,
) -> F64:
    """PV (% of the step) at each sample for ``horizon_s`` after a setpoint step, the loop at
    rest before it; sample 0 is the last one before the step. ``u_range`` limits the output's
    move from rest, in % of output per 100 % of step (a 5 % step with 35 % of output to spare:
    700), the law's anti-windup gain ``ktau`` taking up the excess, as on the PLC; by default
    the loop is linear."""
    return _closed_loop(kp, ki, kd, k, tau, theta, tau2, dt, tf, horizon_s, u_range, ktau,
                        sp=100.0, load=0.0)  # fmt: skip


def load_response(
    *,
    kp: float,
    ki: float,
    kd: float,
    k: float,
    tau: float,
    theta: float,
    tau2: float = 0.0,
    dt: float = 1.0,
    tf: float = 0.1,
    horizon_s: float = 600.0,
    u_range: float = math.inf,
    ktau: float = 0.1,
) -> F64:
    """PV at each sample for ``horizon_s`` after a load of 100 (output units) steps onto the
    plant's input, the loop at rest at its setpoint before it; sample 0 is the last one before
    the load. A PI loop that settles integrates the error to -100 / ki. ``u_range`` as in
    :func:`step_response`, per 100 of load."""
    return _closed_loop(kp, ki, kd, k, tau, theta, tau2, dt, tf, horizon_s, u_range, ktau,
                        sp=0.0, load=100.0)  # fmt: skip


def _closed_loop(
    kp: float, ki: float, kd: float, k: float, tau: float, theta: float, tau2: float, dt: float,
    tf: float, horizon_s: float, u_range: float, ktau: float, *, sp: float, load: float,
) -> F64:  # fmt: skip
    """The sampled loop from rest, the setpoint at ``sp`` and ``load`` on the plant's input
    (:func:`step_response`, :func:`load_response`)."""
    if dt <= 0 or tau <= 0 or tau2 < 0 or theta < 0 or horizon_s < dt or not u_range > 0:
        raise ValueError(
            "dt, tau and u_range must be > 0, tau2 and theta >= 0 and horizon_s >= dt"
        )
    phi, g0, g1, n = plant_coeffs(k=k, tau=tau, theta=theta, tau2=tau2, dt=dt)
    coeffs = np.concatenate([phi.reshape(-1), g0, g1])
    steps = int(horizon_s / dt)
    return _engine()(kp, ki, kd, ktau, tf, coeffs, n, dt, steps, u_range, sp, load)


def plant_coeffs(
    *, k: float, tau: float, theta: float, tau2: float, dt: float
) -> tuple[F64, F64, F64, int]:
    """The sampled plant behind the zero-order hold: (Phi, g0, g1, n) of
    x_{k+1} = Phi x_k + g0 u_{k-n} + g1 u_{k-n-1}, its output the state's second component."""
    n = int(theta // dt)
    f = theta - n * dt
    if tau2 > 0:
        flow = _two_lags(k, tau, tau2)
        phi, _ = flow(dt)
        e_rest, g0 = flow(dt - f)
        _, g_f = flow(f)
        g1 = e_rest @ g_f
    else:  # one lag: the state's second component alone, x_{k+1} = a x_k + b0 u + b1 u'
        a = math.exp(-dt / tau)
        af = math.exp(-f / tau)
        phi = np.array([[0.0, 0.0], [0.0, a]])
        g0 = np.array([0.0, k * (1.0 - a / af)])
        g1 = np.array([0.0, k * (a / af - a)])
    return phi, g0, g1, n


def _two_lags(k: float, tau: float, tau2: float) -> Callable[[float], tuple[F64, F64]]:
    """h -> (e^{A h}, Gamma(h)) of the two lags in series, x1' = (K u - x1) / tau,
    x2' = (x1 - x2) / tau2: in closed form (the matrix exponential of a triangular 2x2), or by
    ``expm`` where the two time constants all but coincide."""
    if abs(tau - tau2) < 1e-6 * tau:
        a_mat = np.array([[-1.0 / tau, 0.0], [1.0 / tau2, -1.0 / tau2]])
        b_vec = np.array([k / tau, 0.0])

        def by_expm(h: float) -> tuple[F64, F64]:
            m = np.zeros((3, 3))
            m[:2, :2], m[:2, 2] = a_mat * h, b_vec * h
            e = expm(m)
            return e[:2, :2], e[:2, 2]

        return by_expm
    r = tau / (tau - tau2)

    def closed(h: float) -> tuple[F64, F64]:
        e1, e2 = math.exp(-h / tau), math.exp(-h / tau2)
        phi = np.array([[e1, 0.0], [r * (e1 - e2), e2]])
        gamma = np.array([k * (1.0 - e1), k * (1.0 - (tau * e1 - tau2 * e2) / (tau - tau2))])
        return phi, gamma

    return closed


_LOOP: list[Callable[..., F64]] = []


def _engine() -> Callable[..., F64]:
    """The loop to run: numba's compile of ``loopmath.sampled.closed_loop`` (``loopmath.jit``),
    the Python function itself without numba. Chosen once per process."""
    if not _LOOP:
        compiled: Callable[..., F64] = sampled.closed_loop
        try:
            from loopmath import jit

            compiled = jit.closed_loop
        except ImportError:  # pragma: no cover - numba is a dependency; a bare install
            pass
        _LOOP.append(compiled)
    return _LOOP[0]


def overshoot_pct(y: F64) -> float:
    """% overshoot of a response to a step of 100 (as :func:`step_response` gives)."""
    return max(0.0, float(np.max(y)) - 100.0)
