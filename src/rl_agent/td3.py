"""TD3 (Algorithm 1) as named, pure pieces plus one small stateful updater.

Names follow Spinning Up: ``q1``, ``q1_target``, ``policy_delay``, ``target_noise``, ``polyak``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from rl_agent.config import AgentConfig
from rl_agent.networks import KD_WEIGHT, KI_WEIGHT, PidActor, TwinCritic


@dataclass
class Batch:
    """Transitions: s (B,H,5), u (B,1) applied output %, r (B,1), s2 (B,H,5) and the
    bootstrap discount (B,1): gamma for one-step returns, gamma^n for n-step ones."""

    s: torch.Tensor
    u: torch.Tensor
    r: torch.Tensor
    s2: torch.Tensor
    discount: torch.Tensor | None = None


def target_actions(
    actor_target: PidActor,
    s2: torch.Tensor,
    *,
    target_noise: float,
    noise_clip: float,
    u_lo: float,
    u_hi: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Target policy smoothing: mu'(s') + clip(N(0, sigma), -c, c), saturated like the PLC."""
    u2: torch.Tensor = actor_target(s2)
    noise = torch.randn(u2.shape, generator=generator, dtype=u2.dtype) * target_noise
    return (u2 + noise.clamp(-noise_clip, noise_clip)).clamp(u_lo, u_hi)


def td_target(
    r: torch.Tensor, q1_target: torch.Tensor, q2_target: torch.Tensor, gamma: float | torch.Tensor
) -> torch.Tensor:
    """Clipped double-Q target y = r + gamma * min(Q1', Q2') (no terminal states: episodes are timers)."""
    return r + gamma * torch.minimum(q1_target, q2_target)


def critic_loss(q1: torch.Tensor, q2: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()


def invert_gradients(
    dq_du: torch.Tensor, u: torch.Tensor, u_lo: float, u_hi: float
) -> torch.Tensor:
    """eq. Gradients: scale dQ/du by (u_hi - u)/(u_hi - u_lo) where it pushes u up, by
    (u - u_lo)/(u_hi - u_lo) where it pushes u down; beyond a bound the sign reverses."""
    width = u_hi - u_lo
    scaled: torch.Tensor = torch.where(
        dq_du > 0, dq_du * (u_hi - u) / width, dq_du * (u - u_lo) / width
    )
    return scaled


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, polyak: float) -> None:
    """target <- polyak * target + (1 - polyak) * online."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.mul_(polyak).add_(o, alpha=1.0 - polyak)


class TD3:
    """Owns the actor, the twin critics, their targets and optimisers."""

    def __init__(self, cfg: AgentConfig, actor: PidActor, critic: TwinCritic) -> None:
        self.cfg = cfg
        self.actor = actor
        self.critic = critic
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        self.actor_opt: torch.optim.Optimizer
        if cfg.actor_optimizer == "normalised":
            self.actor_opt = torch.optim.SGD(actor.parameters(), lr=cfg.actor_lr, momentum=0.9)
        else:
            self.actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
        self.updates = 0
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.u_lo, self.u_hi = (
            cfg.u_lo,
            cfg.u_hi,
        )  # the PLC's output limits; the trainer keeps them current

    def update(
        self, b: Batch, actor_s: torch.Tensor | None = None, *, actor: bool = True
    ) -> dict[str, float]:
        """One critic step; every ``policy_delay`` steps one actor step (on ``actor_s``, or on
        the batch's states; none while ``actor`` is False: the critic's warm-up) and the
        polyak updates."""
        cfg = self.cfg
        with torch.no_grad():
            u2 = target_actions(
                self.actor_target,
                b.s2,
                target_noise=cfg.target_noise,
                noise_clip=cfg.noise_clip,
                u_lo=self.u_lo,
                u_hi=self.u_hi,
                generator=self.generator,
            )
            q1_t, q2_t = self.critic_target(b.s2, u2)
            y = td_target(b.r, q1_t, q2_t, cfg.gamma if b.discount is None else b.discount)
        q1, q2 = self.critic(b.s, b.u)
        loss_q = critic_loss(q1, q2, y)
        self.critic_opt.zero_grad()
        loss_q.backward()  # type: ignore[no-untyped-call]
        self.critic_opt.step()
        self.updates += 1
        out = {"loss_q": float(loss_q.detach()), "q": float(q1.detach().mean())}
        if self.updates % cfg.policy_delay == 0:
            if actor:
                out["loss_pi"] = self.actor_step(b.s if actor_s is None else actor_s)
                polyak_update(self.actor_target, self.actor, cfg.polyak)
            polyak_update(self.critic_target, self.critic, cfg.polyak)
        return out

    def dq_du(
        self, q_net: nn.Module, s: torch.Tensor, u_d: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Q(s, u) and dQ/du at ``u_d`` (which requires grad); with ``constrained``, dQ/du
        inverted at the limits: what the actor step follows."""
        q: torch.Tensor = q_net(s, u_d)
        (dq,) = torch.autograd.grad(q.sum(), u_d)
        if self.cfg.constrained:
            dq = invert_gradients(dq, u_d.detach(), self.u_lo, self.u_hi)
        return q, dq

    def _consensus_grads(
        self, s: torch.Tensor, u: torch.Tensor, u_d: torch.Tensor, dq1: torch.Tensor
    ) -> None:
        """Q1's gradient on the actor's weights, zero for each weight whose gradient under Q2
        has the other sign: a gain moves only where the twin critics agree on its direction."""
        _, dq2 = self.dq_du(self.critic.q2, s, u_d)
        params = [p for p in self.actor.parameters() if p.requires_grad]
        n = u.shape[0]
        g1 = torch.autograd.grad(u, params, grad_outputs=-dq1 / n, retain_graph=True)
        g2 = torch.autograd.grad(u, params, grad_outputs=-dq2 / n)
        for p, a, b in zip(params, g1, g2, strict=True):
            p.grad = torch.where(a * b > 0, a, torch.zeros_like(a))

    def actor_step(self, s: torch.Tensor) -> float:
        """Ascend Q1(s, mu(s)); with ``constrained``, through inverted gradients at the limits."""
        self.critic.requires_grad_(False)
        try:
            u = self.actor(s)
            u_d = u.detach().requires_grad_(True)
            q, dq = self.dq_du(self.critic.q1, s, u_d)
            self.actor_opt.zero_grad()
            if self.cfg.actor_consensus:
                self._consensus_grads(s, u, u_d, dq)
            else:
                u.backward(-dq / u.shape[0])  # d(-mean Q)/d theta
            if self.cfg.actor_optimizer == "normalised":
                # one step of fixed length along the gradient: the gains share one scale, so a
                # gain whose gradient is weak moves little (Adam would move each at full rate)
                grads = [p.grad for p in self.actor.parameters() if p.grad is not None]
                norm = torch.linalg.vector_norm(torch.cat([g.flatten() for g in grads]))
                for g in grads:
                    g.div_(norm + 1e-12)
            rates = {KI_WEIGHT: self.cfg.ki_lr_scale, KD_WEIGHT: self.cfg.kd_lr_scale}
            rates = {i: r for i, r in rates.items() if r != 1.0}
            before = self.actor.theta.detach().clone() if rates else None
            self.actor_opt.step()
            # ki's and kd's weights at rates of their own: an optimiser's step on a weight is
            # its learning rate times what it computes
            if before is not None:
                with torch.no_grad():
                    for i, r in rates.items():
                        self.actor.theta[i] = before[i] + r * (self.actor.theta[i] - before[i])
            self.actor.hold_kd_floor()
            return float(-q.detach().mean())
        finally:
            self.critic.requires_grad_(True)
