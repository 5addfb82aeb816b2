"""bench.actor_gradient: each gain's share of the actor's gradient, kicks and the rest apart."""

from __future__ import annotations

import pytest
import torch
from bench import actor_gradient

from hc900 import pid_law
from rl_agent.config import AgentConfig
from rl_agent.networks import OBS_DIM, PidActor, TwinCritic
from rl_agent.td3 import TD3


def states() -> torch.Tensor:
    """Four states: one setpoint kick (de 5 %), three samples of the response after it."""
    s = torch.zeros(4, 3, OBS_DIM, dtype=torch.float64)
    s[:, -1, 0] = torch.tensor([5.0, -0.2, -0.1, 0.05])  # de
    s[:, -1, 1] = torch.tensor([5.0, 4.0, 3.0, 2.0])  # dt*e
    s[:, -1, 2] = torch.tensor([0.0, 0.01, -0.02, 0.03])  # -d2yf
    s[:, -1, 4] = 40.0  # u_prev
    return s


def test_each_share_is_dq_du_times_the_gains_feature_split_at_the_kicks() -> None:
    """With dQ/du = 50 - u (Q = -(u - 50)^2 / 2), each gain's share is the mean over states of
    (50 - u) times its feature, times the gain, the kick's state apart from the rest."""
    s = states()
    u = torch.tensor([[60.0], [45.0], [41.0], [44.0]], dtype=torch.float64)
    dq = 50.0 - u
    gains = {"kp": 2.0, "ki": 0.03, "kd": 4.0}
    kick = actor_gradient.kicks(s, 1.0)
    assert kick.tolist() == [True, False, False, False]
    out = actor_gradient.gradient_shares(dq, s, gains, kick)
    d = [-10.0, 5.0, 9.0, 6.0]
    kp_rest = (5.0 * -0.2 + 9.0 * -0.1 + 6.0 * 0.05) * 2.0 / 4
    assert out["kp"].kick == pytest.approx(-10.0 * 5.0 * 2.0 / 4)
    assert out["kp"].rest == pytest.approx(kp_rest)
    assert out["kp"].total == pytest.approx(-25.0 + kp_rest)
    assert out["ki"].kick == pytest.approx(-10.0 * 5.0 * 0.03 / 4)
    ki_rest = sum(a * e for a, e in zip(d[1:], [4.0, 3.0, 2.0], strict=True)) * 0.03 / 4
    assert out["ki"].rest == pytest.approx(ki_rest)
    assert out["kd"].kick == pytest.approx(0.0)
    kd_rest = sum(a * x for a, x in zip(d[1:], [0.01, -0.02, 0.03], strict=True)) * 4.0 / 4
    assert out["kd"].rest == pytest.approx(kd_rest)
    # a higher threshold counts no kick: everything is in the rest
    none = actor_gradient.gradient_shares(dq, s, gains, actor_gradient.kicks(s, 6.0))
    assert none["kp"].kick == 0.0 and none["kp"].rest == pytest.approx(out["kp"].total)


def test_the_shares_sum_to_the_gradient_the_actor_step_follows() -> None:
    """On the real networks, with dQ1/du as the actor step takes it (``TD3.dq_du``), the three
    totals are d mean Q1 / d ln(gain): autograd's gradient of mean Q1(s, mu(s)) on the gains,
    times each gain."""
    torch.manual_seed(0)
    cfg = AgentConfig()
    actor = PidActor(4.0, 4 / 60, 0.04, 0.1)
    critic = TwinCritic(cfg.hidden)
    td3 = TD3(cfg, actor, critic)
    s = states()
    g = actor.gains().detach().requires_grad_(True)
    o = s[:, -1, :]
    u = pid_law.output(*(o[:, i : i + 1] for i in range(OBS_DIM)), g[0], g[1], g[2], g[3])
    assert torch.equal(u, actor(s))  # the actor's own output
    critic.q1(s, u).mean().backward()
    assert g.grad is not None
    _, dq = td3.dq_du(critic.q1, s, u.detach().requires_grad_(True))
    kp, ki, kd, _ = actor.as_tuple()
    shares = actor_gradient.gradient_shares(
        dq, s, {"kp": kp, "ki": ki, "kd": kd}, actor_gradient.kicks(s, 1.0)
    )
    for i, name in enumerate(("kp", "ki", "kd")):
        expected = float(g.grad[i]) * (kp, ki, kd)[i]
        assert expected != 0.0
        assert shares[name].total == pytest.approx(expected, rel=1e-6, abs=1e-12)
