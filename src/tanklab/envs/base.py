"""What both environments share: the PLC session they step, its address, the named cost, and
closing (a PLC of the environment's own is stopped; one of others is left running)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from loopmath.metrics import MetricsError, step_metrics
from rl_agent.rewards import COSTS, DU2_WEIGHT, Array
from tanklab.envs.session import PlcSession

Obs = npt.NDArray[np.float32]
Act = npt.NDArray[np.float32]
RESPONSE = ("iae", "ise", "tv", "tv_u", "os", "st")  # what a tuning env observes of an episode


def check_schedule(episodes: int, hold_s: float, settle_s: float, *, min_hold_s: float) -> None:
    """A tuning environment's schedule, or ValueError naming the argument."""
    for name, v, lo in (("episodes", episodes, 1), ("hold_s", hold_s, min_hold_s)):
        if not v >= lo:
            raise ValueError(f"{name}: must be at least {lo:g}, not {v}")
    if not settle_s >= 0:
        raise ValueError(f"settle_s: must be >= 0, not {settle_s}")


def response_features(
    y: npt.NDArray[np.float64], sp: float, u: npt.NDArray[np.float64], dt: float, hold_s: float
) -> dict[str, float]:
    """A training episode's response as a tuning environment observes it: the paper's metrics
    (``loopmath.metrics``), the overshoot as a fraction and the settling time as a fraction of
    the hold (1 if it never settled); all 0 if there was no step."""
    try:
        m = step_metrics(y, np.full_like(y, sp), u, dt)
    except MetricsError:  # no step (the level was at the setpoint already)
        return dict.fromkeys(RESPONSE, 0.0)
    return {
        "iae": m.iae, "ise": m.ise, "tv": m.tv,
        "tv_u": 0.0 if math.isnan(m.tv_u) else m.tv_u,
        "os": m.os_pct / 100.0,
        "st": 1.0 if math.isnan(m.st_s) else m.st_s / hold_s,
    }  # fmt: skip


def named_cost(reward: str, du2_weight: float = DU2_WEIGHT) -> Callable[[Array, Array], Array]:
    """The paper's cost called ``reward`` as a function of (e, du), with the move penalty's
    weight ``du2_weight``; ValueError naming the argument otherwise."""
    if reward not in COSTS:
        raise ValueError(f"reward: unknown {reward!r}; choose from {', '.join(COSTS)}")
    if not du2_weight >= 0:
        raise ValueError(f"du2_weight: must be >= 0, not {du2_weight!r}")
    fn = COSTS[reward]
    return lambda e, du: fn(e, du, du2_weight)


class PlcEnv(gym.Env[Obs, Act]):
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention
    session: PlcSession

    def _connect(
        self, host: str | None, port: int, unit: int, speed: str | float,
        noise_cm: float | None, timeout_s: float,
    ) -> None:  # fmt: skip
        self.session = PlcSession(
            host=host, port=port, unit=unit, speed=speed, noise_cm=noise_cm, timeout_s=timeout_s
        )

    @property
    def address(self) -> tuple[str, int]:
        """The PLC's (host, port)."""
        return self.session.address

    def _leave(self, session: PlcSession) -> None:
        """What to put back on a PLC of others before closing (nothing by default)."""

    def close(self) -> None:
        session = getattr(self, "session", None)
        if session is None:
            return
        if session.plc is not None and session.part is None:
            self._leave(session)
        session.close()
        del self.session
