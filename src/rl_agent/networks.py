"""The networks: the PID as the actor, a GRU critic, twin critics.

Shapes: a state is a history of observations, ``(B, H, 5)`` with o = [de, dt*e, -d2yf, dt*eu,
u_prev] (``hc900.pid_law.Features``, what the PID's gains multiply); an action is the PID
output ``(B, 1)`` in %. The actor computes ``pid_law.output``: the PLC's own formula.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from hc900 import pid_law

OBS_DIM = len(pid_law.Features._fields)
# With ``kd_unit`` kd = kd_unit * softplus(beta w) / beta: linear in w above about 1/beta, and
# multiplicative below (from a small kd it grows, or shrinks, by a factor per step; it never
# sticks at 0 as a clamp would)
KD_BETA = 10.0
# the indices of ki's and kd's weights in PidActor.theta: (kp, ki, kd, ktau)
KI_WEIGHT, KD_WEIGHT = 1, 2


def inverse_softplus(x: float) -> float:
    """theta with softplus(theta) = x (x > 0)."""
    return x + math.log(-math.expm1(-x))


def inverse_sigmoid(x: float) -> float:
    return math.log(x / (1.0 - x))


class PidActor(nn.Module):
    """The incremental PID law (eq. SS2) as a shallow network.

    Its weights are the inverse-softplus of kp, ki, kd and the inverse-sigmoid of ktau, so the
    gains stay positive and ktau in (0, 1). ``forward`` returns u_hat (before saturation): the
    PLC saturates, and the actor update handles the limits by inverting gradients.

    With ``scale`` (kp0, ki0, kd0) the weights are the inverse-softplus of each gain over its
    scale, so that one optimiser step moves kp, ki and kd by comparable fractions; the law and
    its gains are the same. With ``kd_unit`` (s) kd is about that weight times kd_unit instead
    (``KD_BETA``): one optimiser step moves it by a fixed amount, not a fraction of itself
    (from the paper's kd0 = 0.01 kp a fraction of kd0 takes hundreds of episodes to reach the
    seconds of derivative time a loop like this one can use).
    """

    scale: torch.Tensor

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        ktau: float,
        scale: tuple[float, float, float] | None = None,
        kd_unit: float | None = None,
        kd_floor: float = 0.0,
    ) -> None:
        super().__init__()
        self.register_buffer("scale", torch.tensor(scale or (1.0, 1.0, 1.0), dtype=torch.float64))
        self.kd_unit = kd_unit
        self.theta = nn.Parameter(torch.zeros(4, dtype=torch.float64))
        self.kd_w_min = -math.inf
        self.set_gains(kp, ki, kd, ktau)  # the start as given; the floor holds from the first step
        if kd_floor > 0:
            self.kd_w_min = self._kd_weight(kd_floor)

    def _kd_weight(self, kd: float) -> float:
        tiny = 1e-6
        if self.kd_unit:
            return inverse_softplus(KD_BETA * max(kd / self.kd_unit, tiny)) / KD_BETA
        return inverse_softplus(max(kd / float(self.scale[2]), tiny))

    @torch.no_grad()
    def hold_kd_floor(self) -> None:
        """Keep kd's weight at or above the floor's: below it softplus is exponential, and a
        run of negative steps there leaves kd where positive ones take episodes to undo."""
        if self.theta[2] < self.kd_w_min:
            self.theta[2] = self.kd_w_min

    @torch.no_grad()
    def set_gains(self, kp: float, ki: float, kd: float, ktau: float) -> None:
        tiny = 1e-6  # softplus never reaches 0: a zero gain starts as a tiny one
        sc = [float(x) for x in self.scale]
        kd_w = max(self._kd_weight(kd), self.kd_w_min)
        self.theta.copy_(torch.tensor([
            inverse_softplus(max(kp / sc[0], tiny)), inverse_softplus(max(ki / sc[1], tiny)),
            kd_w, inverse_sigmoid(ktau),
        ], dtype=torch.float64))  # fmt: skip

    def gains(self) -> torch.Tensor:
        """(kp, ki, kd, ktau)."""
        kp_ki = nn.functional.softplus(self.theta[:2]) * self.scale[:2]
        if self.kd_unit:  # kd about linear in its weight, in steps of kd_unit, and positive
            kd = nn.functional.softplus(self.theta[2:3], beta=KD_BETA) * self.kd_unit
        else:
            kd = nn.functional.softplus(self.theta[2:3]) * self.scale[2:3]
        return torch.cat([kp_ki, kd, torch.sigmoid(self.theta[3:])])

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """u_hat for the last observation of each state: (B, H, 5) -> (B, 1)."""
        o = state[:, -1, :]
        kp, ki, kd, ktau = self.gains()
        de, dt_e, neg_d2yf, dt_eu, u_prev = (o[:, i : i + 1] for i in range(OBS_DIM))
        u_hat: torch.Tensor = pid_law.output(de, dt_e, neg_d2yf, dt_eu, u_prev, kp, ki, kd, ktau)
        return u_hat

    def as_tuple(self) -> tuple[float, float, float, float]:
        kp, ki, kd, ktau = (float(x) for x in self.gains().detach())
        return kp, ki, kd, ktau


class GruCritic(nn.Module):
    """Q(s, u): a GRU over the state history; its last hidden state, with the action, into an MLP.

    Inputs are standardised with fixed offsets and scales (buffers, saved with the weights),
    set from the first data the agent sees."""

    obs_scale: torch.Tensor
    obs_offset: torch.Tensor
    u_norm: torch.Tensor

    def __init__(
        self,
        hidden: int = 64,
        obs_scale: torch.Tensor | None = None,
        obs_offset: torch.Tensor | None = None,
        u_offset: float = 0.0,
        u_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.gru = nn.GRU(OBS_DIM, hidden, batch_first=True, dtype=torch.float32)
        self.mlp = nn.Sequential(
            nn.Linear(hidden + 1, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, 1),
        )  # fmt: skip
        self.register_buffer(
            "obs_scale",
            obs_scale if obs_scale is not None else torch.ones(OBS_DIM, dtype=torch.float64),
        )
        self.register_buffer(
            "obs_offset",
            obs_offset if obs_offset is not None else torch.zeros(OBS_DIM, dtype=torch.float64),
        )
        self.register_buffer("u_norm", torch.tensor([u_offset, u_scale], dtype=torch.float64))

    def forward(self, state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(B, H, 5), (B, 1) -> (B, 1)."""
        x = ((state - self.obs_offset) / self.obs_scale).float()
        _, h = self.gru(x)
        un = ((u - self.u_norm[0]) / self.u_norm[1]).float()
        q: torch.Tensor = self.mlp(torch.cat([h[-1], un], dim=1))
        return q.double()


class TwinCritic(nn.Module):
    """Q1 and Q2, for the clipped double-Q target."""

    def __init__(self, hidden: int = 64, **norm: object) -> None:
        super().__init__()
        self.q1 = GruCritic(hidden, **norm)  # type: ignore[arg-type]
        self.q2 = GruCritic(hidden, **norm)  # type: ignore[arg-type]

    def forward(self, state: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.q1(state, u), self.q2(state, u)
