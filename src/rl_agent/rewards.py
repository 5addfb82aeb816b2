"""The paper's costs (reward r = -cost), by name. ``e`` in cm, ``du`` in % of output."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def hybrid(e: Array) -> Array:
    """|e| near the origin, a parabola beyond |e| = 1 (eq. hybridReward)."""
    a = np.abs(e)
    return np.where(a < 1.0, a, (e**2 + 1.0) / 2.0)


DU2_WEIGHT = 0.1  # the move penalty's weight in the *_du2 costs

COSTS: dict[str, Callable[[Array, Array], Array]] = {
    "abs_du2": lambda e, du: (
        np.abs(e) + DU2_WEIGHT * du**2
    ),  # eq. baselineReward2: the paper's best
    "sq_du2": lambda e, du: e**2 + DU2_WEIGHT * du**2,  # eq. baselineReward1
    "hybrid": lambda e, du: hybrid(e),  # eq. hybridReward
    "hybrid_du2": lambda e, du: hybrid(e) + DU2_WEIGHT * du**2,  # eq. hybridPenalty
}


def reward(name: str, e: Array, du: Array) -> Array:
    """r = -cost(e, du)."""
    try:
        cost = COSTS[name]
    except KeyError:
        raise ValueError(f"unknown reward {name!r}; choose from {', '.join(COSTS)}") from None
    return -cost(np.asarray(e, dtype=float), np.asarray(du, dtype=float))
