"""The paper's incremental PID law (eq. SS2), as a pure step function.

Every quantity is in percent of range, as in Honeywell's controllers: ``y`` and ``y_sp`` in % of
the PV span, ``u`` in % of the output span. One call is one sample of the loop:

    e_t      = y_sp - y_t ;  de_t = e_t - e_{t-1}
    dyf_t    = Tf * dyf_{t-1} + (1 - Tf) * (y_t - y_{t-1}) / dt
    d2yf_t   = (dyf_t - dyf_{t-1}) / dt
    eu_{t-1} = u_hat_{t-1} - u_{t-1}
    u_hat_t  = kp*de_t + ki*dt*e_t - kd*d2yf_t + ktau*dt*eu_{t-1} + u_{t-1}
    u_t      = clip(u_hat_t, u_lo, u_hi)

The observation the RL agent sees is ``[de, dt*e, -d2yf, dt*eu, u_{t-1}]``: exactly the
features the gains multiply. This module is the law's one owner: the soft-PLC's scan runs
``step``, the agent's replay rebuilds the observations of recorded samples with
``features_of_samples`` and its actor computes ``output`` on them, so the three cannot disagree.
``step`` and ``track`` take floats (one loop) or numpy arrays of one shape (a batch of loops,
``twotank.batch``), with the same code.
"""

from __future__ import annotations

from typing import Any, NamedTuple, TypeVar

import numpy as np
import numpy.typing as npt

T = TypeVar("T")  # a float, a numpy array or a torch tensor: ``output`` is only * and +
F64 = npt.NDArray[np.float64]


class LoopGains(NamedTuple):
    """Gains of one loop in the law's own units."""

    kp: float  # % output per % PV
    ki: float  # 1/s
    kd: float  # s (see hc900.tuning for how the law scales it)
    ktau: float  # anti-windup gain, 1/s, in [0, 1]
    tf: float  # derivative filter coefficient, in [0, 1]


class PidState(NamedTuple):
    """What the law remembers from the previous sample."""

    y: float  # PV, % of span
    e: float  # error, % of span
    dyf: float  # filtered PV slope, %/s
    u: float  # output sent, % of span
    u_hat: float  # output proposed before saturation, % of span


class Features(NamedTuple):
    """The observation o_t: the four terms the gains multiply, and the previous output."""

    de: float
    dt_e: float
    neg_d2yf: float
    dt_eu: float
    u_prev: float


def initial_state(y: float, y_sp: float, u: float) -> PidState:
    """State of a loop at rest: PV steady at ``y``, output ``u``, no excess over the limits."""
    return PidState(y=y, e=y_sp - y, dyf=0.0, u=u, u_hat=u)


def features(
    state: PidState, y: float, y_sp: float, dt: float, tf: float
) -> tuple[Features, float]:
    """The observation for this sample and the new filtered slope ``dyf_t``."""
    e = y_sp - y
    dyf = tf * state.dyf + (1.0 - tf) * (y - state.y) / dt
    d2yf = (dyf - state.dyf) / dt
    return Features(e - state.e, dt * e, -d2yf, dt * (state.u_hat - state.u), state.u), dyf


def output(de: T, dt_e: T, neg_d2yf: T, dt_eu: T, u_prev: T, kp: T, ki: T, kd: T, ktau: T) -> T:
    """u_hat_t, the law's output before saturation, from the features and the gains (any
    numeric type that multiplies and adds: one sample, or columns of many)."""
    return kp * de + ki * dt_e + kd * neg_d2yf + ktau * dt_eu + u_prev  # type: ignore[operator,no-any-return]


def percent(value: T, span: tuple[float, float]) -> T:
    """Engineering units to % of ``span`` (lo, hi): what the law computes in."""
    lo, hi = span
    return (value - lo) * (100.0 / (hi - lo))  # type: ignore[operator,return-value]


def features_of_samples(y: F64, y_sp: F64, u: F64, u_hat: F64, dt: float, tf: float) -> F64:
    """The observations of recorded consecutive samples (PV, setpoint, output and proposed
    output, in % of range), by ``features`` itself: row t-1 of the result is o_t for
    t = 1..n-1, sample 0 only seeding the differences. The filtered slope starts at 0 at
    sample 0 (it forgets that within a few samples: Tf^k)."""
    n = len(y)
    obs = np.empty((max(n - 1, 0), len(Features._fields)))
    if n < 2:
        return obs
    state = PidState(float(y[0]), float(y_sp[0] - y[0]), 0.0, float(u[0]), float(u_hat[0]))
    for t in range(1, n):
        f, dyf = features(state, float(y[t]), float(y_sp[t]), dt, tf)
        obs[t - 1] = f
        state = PidState(float(y[t]), float(y_sp[t] - y[t]), dyf, float(u[t]), float(u_hat[t]))
    return obs


def limit(u: Any, lo: Any, hi: Any) -> Any:
    """``u`` within lo .. hi: a float, or elementwise for a batch of loops (twotank.batch)."""
    if isinstance(u, np.ndarray):
        return np.minimum(np.maximum(u, lo), hi)
    return lo if u < lo else hi if u > hi else u


def step(
    state: PidState,
    y: float,
    y_sp: float,
    gains: LoopGains,
    dt: float,
    u_lo: float,
    u_hi: float,
    dither: float = 0.0,
) -> tuple[PidState, float]:
    """One sample of the law: the new state and the saturated output ``u_t``.

    ``dither`` (%) is added to this sample's increment and stays in the output the next
    increment starts from (an exploration step an agent asked for; 0 for the plain law)."""
    f, dyf = features(state, y, y_sp, dt, gains.tf)
    u_hat = (
        output(f.de, f.dt_e, f.neg_d2yf, f.dt_eu, f.u_prev, gains.kp, gains.ki, gains.kd, gains.ktau)
        + dither
    )
    u = limit(u_hat, u_lo, u_hi)
    return PidState(y, y_sp - y, dyf, u, u_hat), u


def track(state: PidState, y: float, y_sp: float, u: float, dt: float, tf: float) -> PidState:
    """Follow a loop in manual: remember PV, error and the operator's output, so that the
    first automatic sample continues from ``u`` without a bump."""
    dyf = tf * state.dyf + (1.0 - tf) * (y - state.y) / dt
    return PidState(y=y, e=y_sp - y, dyf=dyf, u=u, u_hat=u)
