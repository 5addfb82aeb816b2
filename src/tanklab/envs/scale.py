"""The environments' spaces in the units an agent learns in: actions in [-1, 1], observations
bounded and 1-D (the advice of Gymnasium's and Stable-Baselines3's checkers, and the first thing
SB3's guide asks of an agent that does not learn).

A tuning action is (kp, ki, kd) on a log scale between its bounds: -1 is the lower bound, +1 the
upper, 0 their geometric mean. Gains span three to five decades across the family (kp 0.05-100,
ki 1e-5-1 1/s), and a step of the policy should mean the same relative change anywhere in them.
A lower bound of 0 (ki or kd off) cannot sit on a log scale; it is ``KI_FLOOR`` / ``KD_FLOOR``
there, what an HC900 holds as good as off (a Reset of 1e-5 1/s is 0.0006 repeats/min; a Rate of
1 ms is 1.7e-5 min).

A tuning observation is the response's metrics, each as log1p(x) / ``LOG_CAP`` clipped to
[0, 1] (the metrics are non-negative and span decades: IAE 100-2000, ISE up to 1e4 on the
family), and the gains in force as the action that holds them, in [-1, 1].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from hc900 import Tuning

F32 = npt.NDArray[np.float32]
KI_FLOOR = 1e-5  # 1/s: where a lower bound of 0 sits on the log scale
KD_FLOOR = 1e-3  # s
LOG_CAP = 10.0  # log1p(x) / LOG_CAP: 1 at x = e^10 - 1, about 22,000


@dataclass(frozen=True)
class GainScale:
    """(kp, ki, kd) <-> an action in [-1, 1]^3, log-scaled between ``lo`` and ``hi``."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def of(
        cls, kp: tuple[float, float], ki: tuple[float, float], kd: tuple[float, float]
    ) -> GainScale:
        """From (lo, hi) bounds; a lower bound of 0 is the floor, ValueError naming a bad one."""
        floors = (0.0, KI_FLOOR, KD_FLOOR)
        lo, hi = [], []
        for name, (a, b), floor in zip(("kp", "ki", "kd"), (kp, ki, kd), floors, strict=True):
            a = max(a, floor)
            if not (a > 0 and b > a and math.isfinite(b)):
                raise ValueError(f"bounds.{name}: a positive range is needed, not {(a, b)}")
            lo.append(a)
            hi.append(b)
        return cls(lo=(lo[0], lo[1], lo[2]), hi=(hi[0], hi[1], hi[2]))

    def gains(self, action: npt.ArrayLike) -> tuple[float, float, float]:
        """The gains an action asks for (clipped into [-1, 1] first)."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        lo, hi = np.log(self.lo), np.log(self.hi)
        g = np.exp(lo + (a + 1.0) / 2.0 * (hi - lo))
        return float(g[0]), float(g[1]), float(g[2])

    def action(self, kp: float, ki: float, kd: float) -> F32:
        """The action that holds these gains (each clipped into its range first)."""
        g = np.clip(np.array([kp, ki, kd], dtype=np.float64), self.lo, self.hi)
        lo, hi = np.log(self.lo), np.log(self.hi)
        a = 2.0 * (np.log(g) - lo) / (hi - lo) - 1.0
        out: F32 = np.clip(a, -1.0, 1.0).astype(np.float32)
        return out

    def of_tuning(self, g: Tuning) -> F32:
        return self.action(g.kp, g.ki, g.kd)


def squash(values: Sequence[float]) -> list[float]:
    """Non-negative metrics onto [0, 1]: log1p(x) / LOG_CAP, clipped."""
    return [min(math.log1p(max(v, 0.0)) / LOG_CAP, 1.0) for v in values]


def unsquash(z: float) -> float:
    """The metric an observed value stands for (below the cap)."""
    return math.expm1(z * LOG_CAP)


def tuning_obs_space(n_response: int) -> spaces.Box[np.float32]:
    """A tuning environment's observation: ``n_response`` squashed metrics in [0, 1], then the
    gains in force as their action in [-1, 1]."""
    low = np.array([0.0] * n_response + [-1.0] * 3, dtype=np.float32)
    return spaces.Box(low, np.ones_like(low), dtype=np.float32)
