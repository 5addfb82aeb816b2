"""Maximum sensitivity Ms = max_w |1 / (1 + L(jw))| of the loop the PLC actually runs.

The controller is the paper's incremental PID at sample time T (derivative on the filtered
measurement, coefficient Tf), seen from the measurement: with q = exp(-jwT),

    C_y = [kp (1 - q) + ki T + kd (1 - Tf) (1 - q)^2 / (T^2 (1 - Tf q))] / (1 - q)

and the plant is the lag model with its exact delay behind the PLC's zero-order hold:

    L(jw) = C_y(e^{jwT}) * (1 - e^{-jwT}) / (jwT) * K e^{-jw theta} / ((tau jw + 1)(tau2 jw + 1))

(tau2 = 0: the FOPDT model; tau2 > 0: a second lag, as :func:`loopmath.fopdt.fit_sopdt`
fits it, which stands for the rig's small lags where a pure delay does not)

evaluated from w -> 0 up to the Nyquist frequency pi/T.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

C128 = npt.NDArray[np.complex128]
F64 = npt.NDArray[np.float64]


def frequencies(dt: float, n: int = 4000) -> F64:
    """Log-spaced frequencies (rad/s) from far below the loop's dynamics to Nyquist."""
    return np.logspace(-5, np.log10(np.pi / dt * 0.999), n)


def controller_response(w: F64, *, kp: float, ki: float, kd: float, tf: float, dt: float) -> C128:
    """C_y(e^{jwT}) of the incremental PID (see the module docstring): what multiplies a
    process's sampled response, a model's or one measured on the rig, to give L."""
    q = np.exp(-1j * w * dt)
    num = kp * (1 - q) + ki * dt + kd * (1 - tf) * (1 - q) ** 2 / (dt**2 * (1 - tf * q))
    c: C128 = num / (1 - q)
    return c


def loop_response(
    w: F64,
    *,
    kp: float,
    ki: float,
    kd: float,
    tf: float,
    dt: float,
    k: float,
    tau: float,
    theta: float,
    tau2: float = 0.0,
) -> C128:
    """L(jw) for the incremental PID against the lag model (see the module docstring)."""
    c = controller_response(w, kp=kp, ki=ki, kd=kd, tf=tf, dt=dt)
    zoh = (1 - np.exp(-1j * w * dt)) / (1j * w * dt)
    g = k * np.exp(-1j * w * theta) / ((tau * 1j * w + 1) * (tau2 * 1j * w + 1))
    out: C128 = c * zoh * g
    return out


def max_sensitivity(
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
    w: F64 | None = None,
) -> float:
    """Ms of the loop (>= 1; larger is less robust); ``math.inf`` if the closed loop is unstable
    (:func:`encirclements`), where the peak of |S| on the frequency axis alone can be small: on
    held-out 4, (3.78, 0.0106, 75.5) has a peak of 2.56 and its loop grows until the output
    saturates (6 times the tank's robust best)."""
    w = frequencies(dt) if w is None else w
    loop = loop_response(w, kp=kp, ki=ki, kd=kd, tf=tf, dt=dt, k=k, tau=tau, theta=theta,
                         tau2=tau2)  # fmt: skip
    if encirclements(loop) != 0:
        return math.inf
    return peak_sensitivity(loop)


def encirclements(loop: C128) -> int:
    """How many times, clockwise, L(jw) goes round -1 on the whole Nyquist contour, from L on
    an ascending grid of w > 0 up to Nyquist: 0 is a stable closed loop, the open loop having no
    unstable pole (the lag models; the PID's integrator at w = 0 is passed on the right).

    By symmetry the contour's lower half turns 1 + L as much as the upper one, the small arc
    round w = 0 turns it from the conjugate of its first value to that value (clockwise, for an
    integrator), and the close at Nyquist from its last value to that value's conjugate: so
    each whole turn of 1 + L along the grid beyond the difference of its end angles is two
    encirclements (a pair of unstable closed-loop poles)."""
    z = 1.0 + loop
    turned = np.unwrap(np.angle(z))
    extra = (turned[-1] - turned[0]) - (np.angle(z[-1]) - np.angle(z[0]))
    return -2 * round(float(extra) / (2.0 * np.pi))


def peak_sensitivity(loop: C128) -> float:
    """max |1 / (1 + L)| over the frequencies ``loop`` holds L at: Ms of a model's loop, or
    of one whose process response was measured."""
    return float(np.max(np.abs(1.0 / (1.0 + loop))))
