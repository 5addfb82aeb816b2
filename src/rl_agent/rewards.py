"""The paper's costs (reward r = -cost), by name. ``e`` in cm, ``du`` in % of output.

The move penalty's weight ``du2_weight`` (the paper's lambda) is a tuning parameter the paper
leaves to the user ("a reasonable initial choice is lambda = 1/|du|_max"); it used 0.1 in its
own units. In this rig's units (du in % of the flow span) 0.1 prices the proportional kick of a
5 cm step so high that the exact optimum of |e| + 0.1 du^2 is a gentle PI whose evaluation IAE
is 1.21 times the best PID's; at the default, 0.03 (about 1/|du|_max, a 30 % kick), the optimum
has derivative action and evaluates 1.09 times the best PID with kd <= 20 s (at 0.01, 1.005
times; at 0, 0.99). The agent does no better at the lower weights, and its other defaults were
measured at 0.03, so 0.03 stays (``python -m bench.objective``; docs/design-notes.md, rows zx-zz3
and pj1-pw2).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def hybrid(e: Array) -> Array:
    """|e| near the origin, a parabola beyond |e| = 1 (eq. hybridReward)."""
    a = np.abs(e)
    return np.where(a < 1.0, a, (e**2 + 1.0) / 2.0)


PAPER_DU2_WEIGHT = 0.1  # the paper's lambda, in its units
DU2_WEIGHT = 0.03  # the default lambda in this rig's units (module docstring)

Cost = Callable[[Array, Array, float], Array]  # (e, du, du2_weight) -> cost per sample

COSTS: dict[str, Cost] = {
    "abs_du2": lambda e, du, w: np.abs(e) + w * du**2,  # eq. baselineReward2: the paper's best
    "sq_du2": lambda e, du, w: e**2 + w * du**2,  # eq. baselineReward1
    "hybrid": lambda e, du, w: hybrid(e),  # eq. hybridReward
    "hybrid_du2": lambda e, du, w: hybrid(e) + w * du**2,  # eq. hybridPenalty
}


def cost(name: str, e: Array, du: Array, du2_weight: float = DU2_WEIGHT) -> Array:
    """The named cost per sample; ValueError naming the cost if there is no such one."""
    try:
        fn = COSTS[name]
    except KeyError:
        raise ValueError(f"unknown reward {name!r}; choose from {', '.join(COSTS)}") from None
    return fn(np.asarray(e, dtype=float), np.asarray(du, dtype=float), du2_weight)


def reward(name: str, e: Array, du: Array, du2_weight: float = DU2_WEIGHT) -> Array:
    """r = -cost(e, du)."""
    return -cost(name, e, du, du2_weight)
