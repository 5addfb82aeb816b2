"""TD3's pieces against hand-computed values."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from rl_agent.config import AgentConfig
from rl_agent.networks import PidActor, TwinCritic
from rl_agent.rewards import DU2_WEIGHT, reward
from rl_agent.td3 import (
    TD3,
    Batch,
    critic_loss,
    invert_gradients,
    polyak_update,
    target_actions,
    td_target,
)


def test_td_target_by_hand() -> None:
    r = torch.tensor([[-1.0], [-2.0]])
    q1 = torch.tensor([[10.0], [3.0]])
    q2 = torch.tensor([[8.0], [5.0]])
    assert td_target(r, q1, q2, 0.9).flatten().tolist() == pytest.approx(
        [-1 + 0.9 * 8, -2 + 0.9 * 3]
    )
    assert float(critic_loss(q1, q2, torch.tensor([[9.0], [4.0]]))) == pytest.approx(
        (1 + 1) / 2 + (1 + 1) / 2
    )


def test_inverting_gradients_at_and_away_from_the_bounds() -> None:
    u = torch.tensor([0.0, 25.0, 100.0, 110.0, 25.0, 0.0, -10.0])
    dq = torch.tensor([2.0, 2.0, 2.0, 2.0, -2.0, -2.0, -2.0])
    out = invert_gradients(dq, u, 0.0, 100.0).tolist()
    # pushing up: scaled by (100-u)/100 -> 2, 1.5, 0 at the top, reversed (-0.2) beyond it
    # pushing down: scaled by (u-0)/100 -> -0.5, 0 at the bottom, reversed (+0.2) beyond it
    assert out == pytest.approx([2.0, 1.5, 0.0, -0.2, -0.5, 0.0, 0.2])


def test_polyak_by_hand() -> None:
    a, b = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1)
    with torch.no_grad():
        a.weight.fill_(1.0)
        b.weight.fill_(3.0)
    polyak_update(a, b, 0.995)
    assert float(a.weight.detach()) == pytest.approx(0.995 * 1 + 0.005 * 3)


def test_target_smoothing_is_clipped_and_saturated() -> None:
    actor = PidActor(1.0, 1e-9, 1e-9, 0.5)
    s2 = torch.zeros(1000, 3, 5, dtype=torch.float64)
    s2[:, -1, 4] = 50.0  # u_prev = 50, everything else 0: mu(s') = 50
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # as in the update: targets carry no gradient
        u2 = target_actions(
            actor, s2, target_noise=0.2, noise_clip=0.5, u_lo=0.0, u_hi=100.0, generator=g
        )
    assert float((u2 - 50).abs().max()) <= 0.5 + 1e-9
    assert 0.15 < float((u2 - 50).std()) < 0.25
    s2[:, -1, 4] = 99.9
    with torch.no_grad():
        u2 = target_actions(
            actor, s2, target_noise=0.2, noise_clip=0.5, u_lo=0.0, u_hi=100.0, generator=g
        )
    assert float(u2.max()) == 100.0


def batch(n: int = 32, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 4, 5, generator=g, dtype=torch.float64)
    s[..., 4] += 35.0
    s2 = torch.randn(n, 4, 5, generator=g, dtype=torch.float64)
    s2[..., 4] += 35.0
    return Batch(
        s,
        35 + torch.randn(n, 1, generator=g, dtype=torch.float64),
        -torch.rand(n, 1, generator=g, dtype=torch.float64),
        s2,
    )


def make(seed: int = 0, **kw: object) -> TD3:
    torch.manual_seed(seed)
    cfg = AgentConfig(seed=seed, hidden=16, history=4, **kw)  # type: ignore[arg-type]
    return TD3(cfg, PidActor(*cfg.initial_gains), TwinCritic(16))


def test_policy_delay_and_targets() -> None:
    td3 = make(policy_delay=2)  # the paper's: the actor and the targets move every 2nd update
    theta0 = td3.actor.theta.detach().clone()
    target0 = copy.deepcopy(td3.critic_target.state_dict())
    td3.update(batch())
    assert torch.equal(td3.actor.theta, theta0)  # update 1: critic only
    assert all(torch.equal(v, td3.critic_target.state_dict()[k]) for k, v in target0.items())
    out = td3.update(batch(seed=1))
    assert "loss_pi" in out
    assert not torch.equal(td3.actor.theta, theta0)  # update 2: the actor moved ...
    assert not torch.equal(td3.actor_target.theta, theta0)  # ... and the targets followed
    step = td3.actor_target.theta - theta0
    assert torch.allclose(step, 0.005 * (td3.actor.theta - theta0).detach())


def test_a_critic_warm_up_update_moves_the_critics_alone() -> None:
    td3 = make(policy_delay=1)
    theta0 = td3.actor.theta.detach().clone()
    critic0 = copy.deepcopy(td3.critic.state_dict())
    target0 = copy.deepcopy(td3.critic_target.state_dict())
    for i in range(3):
        out = td3.update(batch(seed=i), actor=False)
        assert "loss_pi" not in out
    assert torch.equal(td3.actor.theta, theta0) and torch.equal(td3.actor_target.theta, theta0)
    moved = [k for k, v in critic0.items() if not torch.equal(v, td3.critic.state_dict()[k])]
    assert moved  # the critics learnt, and their targets followed
    assert any(not torch.equal(v, td3.critic_target.state_dict()[k]) for k, v in target0.items())
    assert "loss_pi" in td3.update(batch(seed=9))  # and then the actor steps again
    assert not torch.equal(td3.actor.theta, theta0)


def test_constrained_actor_step_reverses_at_the_limit() -> None:
    """Beyond u_hi, a critic that wants more output moves the gains the other way."""
    td3 = make(constrained=True, u_lo=0.0, u_hi=40.0)
    for p in td3.critic.parameters():
        p.requires_grad_(False)

    class MoreIsBetter(torch.nn.Module):
        def forward(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return u

    td3.critic.q1 = MoreIsBetter()  # type: ignore[assignment]
    s = torch.zeros(16, 4, 5, dtype=torch.float64)
    s[:, -1, 0] = 1.0  # de > 0: kp multiplies it
    s[:, -1, 4] = 30.0  # below the limit: mu = 30 + kp
    kp0 = td3.actor.as_tuple()[0]
    td3.actor_step(s)
    assert td3.actor.as_tuple()[0] > kp0  # room below 40: more kp, more Q
    s[:, -1, 4] = 45.0  # above the limit
    kp1 = td3.actor.as_tuple()[0]
    td3.actor_step(s)
    assert td3.actor.as_tuple()[0] < kp1  # inverted: back towards the feasible range


def test_consensus_moves_a_gain_only_where_the_twin_critics_agree() -> None:
    """Q1 wants more output wherever de > 0 (kp up); Q2 agrees on kp's feature but wants less
    output where e > 0 (ki down): with consensus only kp moves; without it both do."""

    class Linear(torch.nn.Module):
        def __init__(self, w: float) -> None:
            super().__init__()
            self.w = w

        def forward(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return self.w * u

    s = torch.zeros(16, 4, 5, dtype=torch.float64)
    s[:8, -1, 0] = 1.0  # de > 0 in half the states: kp's feature
    s[8:, -1, 1] = 1.0  # dt*e > 0 in the others: ki's
    s[:, -1, 4] = 30.0

    def step(consensus: bool) -> tuple[float, float, float]:
        td3 = make(actor_consensus=consensus)
        for p in td3.critic.parameters():
            p.requires_grad_(False)
        q2 = Linear(1.0)
        td3.critic.q1, td3.critic.q2 = Linear(1.0), q2  # type: ignore[assignment]
        # Q2 = u where kp acts, -u where ki acts: the two agree on kp, not on ki
        q2.forward = lambda s_, u: torch.where(s_[:, -1, 1:2] > 0, -u, u)  # type: ignore[method-assign]
        kp0, ki0, kd0, _ = td3.actor.as_tuple()
        td3.actor_step(s)
        kp, ki, kd, _ = td3.actor.as_tuple()
        return kp - kp0, ki - ki0, kd - kd0

    dkp, dki, dkd = step(True)
    assert dkp > 0 and dki == 0.0 and dkd == 0.0
    dkp, dki, _ = step(False)
    assert dkp > 0 and dki > 0  # Q1 alone: both up


@pytest.mark.parametrize(
    ("field", "index", "others"), [("ki_lr_scale", 1, (0, 2)), ("kd_lr_scale", 2, (0, 1))]
)
def test_ki_and_kd_learn_at_rates_of_their_own(
    field: str, index: int, others: tuple[int, int]
) -> None:
    """With ki_lr_scale (kd_lr_scale), one actor step moves ki's (kd's) weight by that fraction
    of the step it takes at actor_lr, and the other gains' weights by the same as without it."""
    s = torch.zeros(16, 4, 5, dtype=torch.float64)
    s[:8, -1, 0] = 1.0  # de
    s[8:, -1, 1] = 1.0  # dt*e
    s[:, -1, 2] = 0.1  # -d2yf
    s[:, -1, 4] = 30.0

    def step(scale: float) -> list[float]:
        td3 = make(**{field: scale})
        torch.manual_seed(1)
        td3.critic = TwinCritic(16)  # the same critic for both
        before = td3.actor.theta.detach().clone()
        td3.actor_step(s)
        return (td3.actor.theta.detach() - before).tolist()

    full, half = step(1.0), step(0.5)
    assert full[index] != 0.0
    assert half[index] == pytest.approx(0.5 * full[index], rel=1e-12)
    assert all(half[i] == full[i] and full[i] != 0.0 for i in others)


def test_seeding_makes_updates_repeatable() -> None:
    def run(seed: int) -> list[float]:
        td3 = make(seed)
        for i in range(6):
            td3.update(batch(seed=i))
        return td3.actor.theta.detach().tolist()

    assert run(3) == run(3)
    assert run(3) != run(4)


@pytest.mark.parametrize(
    ("name", "e", "du", "cost"),
    [
        ("abs_du2", -2.0, 3.0, 2 + 0.9),
        ("sq_du2", -2.0, 3.0, 4 + 0.9),
        ("hybrid", 0.5, 3.0, 0.5),
        ("hybrid", 3.0, 0.0, 5.0),
        ("hybrid_du2", -3.0, 1.0, 5.1),
    ],
)
def test_rewards_closed_form(name: str, e: float, du: float, cost: float) -> None:
    assert float(reward(name, np.array(e), np.array(du), 0.1)) == pytest.approx(-cost)


def test_the_move_penalty_weight_is_the_agents_setting() -> None:
    e, du = np.array(-2.0), np.array(3.0)
    assert float(reward("abs_du2", e, du)) == pytest.approx(-(2 + DU2_WEIGHT * 9))
    assert float(reward("abs_du2", e, du, 0.0)) == pytest.approx(-2.0)
    assert AgentConfig().du2_weight == DU2_WEIGHT
    with pytest.raises(ValidationError, match="du2_weight"):
        AgentConfig(du2_weight=-0.1)


def test_unknown_reward() -> None:
    with pytest.raises(ValueError, match="unknown reward"):
        reward("nope", np.array(0.0), np.array(0.0))
