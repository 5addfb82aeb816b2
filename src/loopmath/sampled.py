"""The sampled closed loop of ``loopmath.closed_loop``, in plain arithmetic.

One function, :func:`closed_loop`, that numba compiles as it is (``loopmath.jit``) and that
runs under Python where numba is absent. Its own module so that the compiled form and the
function that chooses between the two both import it, and neither the other.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from hc900 import pid_law

F64 = npt.NDArray[np.float64]


def closed_loop(
    kp: float, ki: float, kd: float, ktau: float, tf: float, c: F64, n: int, dt: float,
    steps: int, u_range: float, sp: float = 100.0, load: float = 0.0,
) -> F64:  # fmt: skip
    """The closed loop sample by sample, from rest: the PLC's law (``pid_law.step``) on the PV
    against setpoint ``sp``, its output plus a load ``load`` (in output units, from the first
    sample on) reaching the plant x_{k+1} = Phi x_k + g0 u_{k-n} + g1 u_{k-n-1} (``c``: Phi by
    rows, g0, g1), the PV the state's second component. Plain arithmetic, so that numba
    compiles this same function (``loopmath.jit``); ``held`` is a ring of the last n + 2
    plant inputs."""
    gains = pid_law.LoopGains(kp, ki, kd, ktau, tf)
    size = n + 2
    held = np.zeros(size)  # u_j at j % size; the slots of u_j, j <= 0, are still 0
    state = pid_law.initial_state(0.0, 0.0, 0.0)
    x0 = 0.0
    x1 = 0.0
    y = np.empty(steps + 1)
    y[0] = 0.0
    for i in range(1, steps + 1):
        state, u = pid_law.step(state, x1, sp, gains, dt, -u_range, u_range)
        held[i % size] = u + load
        u_n = held[(i - n) % size]
        u_n1 = held[(i - n - 1) % size]
        x0, x1 = (
            c[0] * x0 + c[1] * x1 + c[4] * u_n + c[6] * u_n1,
            c[2] * x0 + c[3] * x1 + c[5] * u_n + c[7] * u_n1,
        )
        y[i] = x1
    return y
