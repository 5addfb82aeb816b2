"""The PLC's PID law, compiled: numba's form of ``hc900.pid_law``, and of the closed-loop step.

numba compiles the single owners from their source (``register_jitable`` leaves each callable
from Python as it was): the law's functions, and ``loopmath.sampled.closed_loop``, the loop the
model-based checks and searches run hundreds of times per tuning (Ms's companion, the
overshoot, the oracle's model optima). ``pid_law.limit`` dispatches on float or array; its
float form is here, as a numba overload. ``twotank.jit`` compiles the rig's scan on top of
these.

Nothing is cached on disk (a cache keyed on this file would not see a change to the law it
compiles): the first call in a process compiles, in about a second.
``tests/loopmath/test_closed_loop.py`` holds the compiled loop to the Python one.
"""

from __future__ import annotations

from typing import Any

import numba
from numba.extending import overload, register_jitable

from hc900 import pid_law
from loopmath import sampled


# numba compares an overload's signature with its implementation's, annotations and all.
@overload(pid_law.limit)
def _limit_float(u: Any, lo: Any, hi: Any) -> Any:
    def impl(u: Any, lo: Any, hi: Any) -> Any:
        return lo if u < lo else (hi if u > hi else u)

    return impl


for _fn in (pid_law.initial_state, pid_law.features, pid_law.output, pid_law.step, pid_law.track):
    register_jitable(_fn)

closed_loop = numba.njit(cache=False)(sampled.closed_loop)
