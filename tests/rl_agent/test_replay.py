"""Transitions from process data: never across an episode boundary or a gap."""

from __future__ import annotations

import numpy as np
import pytest

from hmi_client.data import Row
from rl_agent.replay import FILTER_WARMUP, ReplayBuffer, Segment, n_step, segments, transitions
from rl_agent.rewards import DU2_WEIGHT
from tests.rows import sample_row

SPAN = (0.0, 100.0)  # the built-in map's level range: 1 cm = 1 %


def row(
    scan: int,
    episode: int,
    *,
    pv: float = 60.0,
    sp: float = 60.0,
    out: float = 35.0,
    flags: str = "",
    run: int = 0,
) -> Row:
    return sample_row(
        plc_run=run, scan=scan, plant_time_s=scan / 10, episode=episode, sp=sp, pv=pv, out=out,
        u_hat=out, flags=flags,
    )  # fmt: skip


def test_segments_break_at_episodes_gaps_and_restarts() -> None:
    rows = [row(10 * k, 1) for k in range(30)]
    rows += [row(300 + 10 * k, 2) for k in range(30)]  # next episode
    rows += [row(600 + 10 * k, 2) for k in range(5, 30)]  # 50 scans missing: a hole
    rows += [row(900, 2, flags="gap")] + [row(910 + 10 * k, 2) for k in range(10)]
    rows += [row(10 * k, 2, run=1) for k in range(12)]  # the PLC restarted
    segs = segments(rows, {1, 2}, every=10)
    assert [len(s.rows) for s in segs] == [30, 30, 25, 11, 12]
    assert all(s.start == 0 for s in segs)
    assert segments(rows, {1}, every=10) == [Segment(rows[:30], 0)]
    # with a lead, a segment takes the contiguous samples before it, of any episode, but never
    # across the hole, the gap or the restart
    led = segments(rows, {2}, every=10, lead=5)
    assert led[0] == Segment(rows[25:60], 5)
    assert [(len(s.rows), s.start) for s in led] == [(35, 5), (25, 0), (11, 0), (12, 0)]


def test_an_episode_learns_from_its_first_action_when_a_lead_is_recorded() -> None:
    h = 4
    lead = [row(10 * k, 0, pv=60.0, sp=60.0, out=35.0) for k in range(FILTER_WARMUP + h)]
    # the step: the first row of episode 1 has the new setpoint and the kicked output
    ep = [row(10 * (len(lead) + k), 1, pv=60.0, sp=65.0, out=55.0) for k in range(20)]
    tr = transitions(
        lead + ep, {1}, every=10, dt=1.0, tf=0.1, history=h, reward_name="abs_du2", pv_span=SPAN
    )
    assert len(tr) == len(ep) - 1  # every action of the episode but the last (no s')
    assert float(tr.u[0, 0]) == 55.0  # the kick ...
    assert float(tr.r[0, 0]) == pytest.approx(-(5.0 + DU2_WEIGHT * 20.0**2))  # ... and its cost
    assert float(tr.s[0, -1, 0]) == pytest.approx(5.0)  # the setpoint jump: de = e_t - e_(t-1)
    # without the lead the same episode starts FILTER_WARMUP + h samples late
    alone = transitions(
        ep, {1}, every=10, dt=1.0, tf=0.1, history=h, reward_name="abs_du2", pv_span=SPAN
    )
    assert len(alone) == len(ep) - 1 - (FILTER_WARMUP + h)


def test_transitions_count_and_reward() -> None:
    n, h = 40, 10
    rows = [row(10 * k, 1, pv=60.0 + 0.01 * k, sp=62.0, out=35.0 + 0.1 * k) for k in range(n)]
    tr = transitions(
        rows, {1}, every=10, dt=1.0, tf=0.1, history=h, reward_name="abs_du2", pv_span=SPAN
    )
    # n rows -> n-1 observations; the first FILTER_WARMUP + h - 1 seed the history, the last has no s'
    assert len(tr) == (n - 1) - (FILTER_WARMUP + h - 1) - 1
    assert tr.s.shape == (len(tr), h, 5) and tr.s2.shape == tr.s.shape
    assert np.array_equal(tr.s[1:], tr.s2[:-1])  # s' of one is s of the next
    # r_t = -(|e_{t+1}| + 0.1 du_t^2): first transition is t = FILTER_WARMUP + h - 1 of the observations,
    # whose u_t is row t+1's output and e_{t+1} is row t+2's error
    t = FILTER_WARMUP + h - 1
    e_next = 62.0 - (60.0 + 0.01 * (t + 2))
    assert float(tr.r[0, 0]) == pytest.approx(-(abs(e_next) + DU2_WEIGHT * 0.1**2))
    assert float(tr.u[0, 0]) == pytest.approx(35.0 + 0.1 * (t + 1))
    # the move penalty's weight is the caller's: without it the reward is the error alone
    plain = transitions(
        rows, {1}, every=10, dt=1.0, tf=0.1, history=h, reward_name="abs_du2", pv_span=SPAN,
        du2_weight=0.0,
    )  # fmt: skip
    assert float(plain.r[0, 0]) == pytest.approx(-abs(e_next))


def test_other_episodes_and_short_runs_give_nothing() -> None:
    rows = [row(10 * k, 3) for k in range(40)]
    assert (
        len(
            transitions(
                rows, {1}, every=10, dt=1.0, tf=0.1, history=10, reward_name="abs_du2", pv_span=SPAN
            )
        )
        == 0
    )
    assert (
        len(
            transitions(
                rows[:12],
                {3},
                every=10,
                dt=1.0,
                tf=0.1,
                history=10,
                reward_name="abs_du2",
                pv_span=SPAN,
            )
        )
        == 0
    )


def test_ring_buffer_keeps_the_newest() -> None:
    rows = [row(10 * k, 1, out=30.0 + k) for k in range(60)]
    tr = transitions(
        rows, {1}, every=10, dt=1.0, tf=0.1, history=4, reward_name="abs_du2", pv_span=SPAN
    )
    buf = ReplayBuffer(size=10, history=4)
    buf.add(tr)
    assert len(buf) == 10
    assert sorted(buf.u[:, 0].tolist()) == sorted(tr.u[-10:, 0].tolist())
    b = buf.sample(64, np.random.default_rng(0))
    assert b.s.shape == (64, 4, 5) and b.u.shape == (64, 1)


def test_n_step_returns_by_hand() -> None:
    r, disc, last = n_step(np.array([1.0, 2.0, 3.0, 4.0]), 2, 0.5)
    assert r.tolist() == [2.0, 3.5, 5.0, 4.0]  # r_t + 0.5 r_(t+1), cut at the segment's end
    assert disc.tolist() == [0.25, 0.25, 0.25, 0.5]
    assert last.tolist() == [1, 2, 3, 3]


def test_n_step_transitions_bootstrap_n_samples_on_and_never_past_the_episode() -> None:
    h, n, gamma = 4, 3, 0.9
    lead = [row(10 * k, 0, pv=60.0, sp=60.0, out=35.0) for k in range(FILTER_WARMUP + h)]
    ep = [row(10 * (len(lead) + k), 1, pv=60.0 + 0.1 * k, sp=65.0, out=50.0 + k) for k in range(12)]
    one = transitions(
        lead + ep, {1}, every=10, dt=1.0, tf=0.1, history=h, reward_name="abs_du2", pv_span=SPAN
    )
    tr = transitions(lead + ep, {1}, every=10, dt=1.0, tf=0.1, history=h,
                     reward_name="abs_du2", pv_span=SPAN, n=n, gamma=gamma)  # fmt: skip
    assert len(tr) == len(one)
    r1 = one.r[:, 0]
    assert tr.r[0, 0] == pytest.approx(r1[0] + gamma * r1[1] + gamma**2 * r1[2])
    assert tr.s2[0] == pytest.approx(one.s2[n - 1])  # the state n samples on
    assert tr.discount[0, 0] == pytest.approx(gamma**n)
    assert tr.r[-1, 0] == pytest.approx(r1[-1]) and tr.discount[-1, 0] == pytest.approx(gamma)
    assert tr.r1[:, 0] == pytest.approx(r1)
    assert one.discount[:, 0] == pytest.approx(0.99)  # one-step: gamma itself


def test_a_replay_saved_before_n_step_returns_loads_with_one_step_discounts() -> None:
    old = ReplayBuffer(4, 2, gamma=0.99)
    d = old.state_dict()
    del d["discount"]  # what a checkpoint from before n-step returns holds
    new = ReplayBuffer(4, 2, gamma=0.97)
    new.load_state_dict(d)
    assert new.discount.shape == (4, 1) and float(new.discount[0, 0]) == pytest.approx(0.97)
