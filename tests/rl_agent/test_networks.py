"""The PID actor is the PLC's PID; the critic's shapes; seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hc900 import pid_law as pid
from hc900.sample import LevelSample
from hmi_client.data import Row
from plc_emulator.config import EmulatorConfig, LoopConfig
from plc_emulator.scan import ScanEngine
from rl_agent.networks import PidActor, TwinCritic, inverse_sigmoid, inverse_softplus
from rl_agent.replay import FILTER_WARMUP, observations
from tests.plc_emulator.helpers import write_tag


def record(e: ScanEngine, samples: int, setpoints: dict[int, float]) -> list[Row]:
    """``samples`` level-loop samples of ``e`` as the recorder writes them, with the setpoint
    written at the sample numbers in ``setpoints``."""
    rows = []
    for k in range(samples):
        if k in setpoints:
            write_tag(e.image, "loop1.wsp", setpoints[k])
        e.advance(10)
        latched = LevelSample.from_values(e.image.values)
        rows.append(Row.recorded(latched, wall_time=0.0, plc_run=0, scan_s=0.1))
    return rows


def test_weights_are_the_inverse_transforms_of_the_gains() -> None:
    a = PidActor(4.0, 4 / 60, 0.04, 0.1)
    assert a.theta.detach().tolist() == pytest.approx(
        [np.log(np.expm1(4.0)), np.log(np.expm1(4 / 60)), np.log(np.expm1(0.04)), np.log(0.1 / 0.9)]
    )
    assert a.as_tuple() == pytest.approx((4.0, 4 / 60, 0.04, 0.1), rel=1e-12)
    assert inverse_softplus(20.0) == pytest.approx(20.0, abs=1e-8)
    assert inverse_sigmoid(0.5) == 0.0


def test_kd_in_seconds_moves_by_a_fixed_amount_per_step_and_stays_positive() -> None:
    """With ``kd_unit`` the same optimiser step moves kd by about the same number of seconds
    whether kd is 2 s or 12 s (relative, it moves by a fraction of kd0 = 0.04 s); and from a
    small kd it shrinks by a factor, never to 0 or below."""
    scale = (4.0, 4 / 60, 0.04)
    for kd in (2.0, 12.0):
        a = PidActor(4.0, 4 / 60, kd, 0.1, scale=scale, kd_unit=10.0)
        assert a.as_tuple() == pytest.approx((4.0, 4 / 60, kd, 0.1), rel=1e-9)
        with torch.no_grad():
            a.theta[2] += 0.02  # one Adam step of lr 0.02
        assert 0.15 < a.as_tuple()[2] - kd <= 0.2  # 10 s x 0.02, a little less near 0
    rel = PidActor(4.0, 4 / 60, 2.0, 0.1, scale=scale)
    with torch.no_grad():
        rel.theta[2] += 0.02
    assert rel.as_tuple()[2] - 2.0 == pytest.approx(0.02 * 0.04, rel=0.01)  # 0.0008 s
    small = PidActor(4.0, 4 / 60, 0.04, 0.1, scale=scale, kd_unit=10.0)
    with torch.no_grad():
        small.theta[2] -= 1.0
    assert 0.0 < small.as_tuple()[2] < 0.04 * 0.01  # a factor e^-10 smaller, still positive


def test_kd_floor_holds_the_actors_kd_from_its_first_step_not_its_start() -> None:
    """``kd_floor`` (s): the paper's start (kd0 = 0.01 kp) stands as given, then no optimiser
    step and no tuning set on the actor takes kd below the floor; above it kd moves freely."""
    scale = (2.0, 2 / 60, 0.02)
    a = PidActor(2.0, 2 / 60, 0.02, 0.1, scale=scale, kd_unit=10.0, kd_floor=0.5)
    assert a.as_tuple()[2] == pytest.approx(0.02)
    with torch.no_grad():
        a.theta[2] -= 1.0  # a run of steps down
    a.hold_kd_floor()
    assert a.as_tuple()[2] == pytest.approx(0.5)
    a.set_gains(2.0, 2 / 60, 0.1, 0.1)  # a projected tuning with less kd than the floor
    assert a.as_tuple()[2] == pytest.approx(0.5)
    a.set_gains(2.0, 2 / 60, 3.0, 0.1)
    with torch.no_grad():
        a.theta[2] -= 0.02
    a.hold_kd_floor()
    assert 2.8 < a.as_tuple()[2] < 3.0
    free = PidActor(2.0, 2 / 60, 0.02, 0.1, scale=scale, kd_unit=10.0)
    with torch.no_grad():
        free.theta[2] -= 1.0
    free.hold_kd_floor()  # no floor: nothing held
    assert free.as_tuple()[2] < 0.001


def test_actor_matches_the_plc_pid_including_saturation() -> None:
    g = pid.LoopGains(kp=4.0, ki=0.05, kd=0.5, ktau=0.3, tf=0.1)
    actor = PidActor(g.kp, g.ki, g.kd, g.ktau)
    rng = np.random.default_rng(3)
    state = pid.initial_state(60.0, 60.0, 35.0)
    obs, us = [], []
    for t in range(300):
        y = 60.0 + 4 * np.sin(t / 15) + rng.normal(0, 0.3)
        sp = 65.0 if t % 100 < 50 else 58.0
        f, _ = pid.features(state, y, sp, 1.0, g.tf)
        state, u = pid.step(state, y, sp, g, 1.0, 20.0, 45.0)  # tight limits: saturates often
        obs.append(list(f))
        us.append((u, state.u_hat))
    x = torch.tensor(obs, dtype=torch.float64)[:, None, :]
    u_hat = actor(x).detach().numpy()[:, 0]
    assert u_hat == pytest.approx([h for _, h in us], abs=1e-6)
    assert np.clip(u_hat, 20.0, 45.0) == pytest.approx([u for u, _ in us], abs=1e-6)
    assert sum(1 for u, h in us if u != h) > 30  # the run did saturate


def test_observations_rebuilt_from_process_data_drive_the_actor_to_the_plcs_output() -> None:
    """Rows as the recorder writes them -> replay's observations -> actor == the PLC's own u_hat."""
    cfg = EmulatorConfig(
        seed=2,
        noise_cm=0.2,
        level=LoopConfig(kp=4, ki=0.05, kd=0.3, ktau=0.2, dt_s=1.0, sp=60, out_hi=42),
    )
    rows = record(ScanEngine(cfg), 400, {20: 66.0, 200: 61.0})
    obs, _, _ = observations(rows, dt=1.0, tf=0.1, pv_span=(0.0, 100.0))
    actor = PidActor(4.0, 0.05, 0.3, 0.2)
    u_hat = actor(torch.tensor(obs)[:, None, :]).detach().numpy()[:, 0]
    w = FILTER_WARMUP  # the derivative filter's unknown start has faded by then
    got, want = u_hat[w:], np.array([r.u_hat for r in rows[1:]])[w:]
    assert got == pytest.approx(want, abs=1e-6)
    assert np.clip(u_hat[w:], 0.0, 42.0) == pytest.approx([r.out for r in rows[1 + w :]], abs=1e-6)
    assert any(r.out == 42.0 for r in rows)  # saturated at the constraint


def test_critic_shapes_and_twins_differ() -> None:
    torch.manual_seed(0)
    c = TwinCritic(hidden=16)
    s = torch.randn(8, 10, 5, dtype=torch.float64)
    u = torch.randn(8, 1, dtype=torch.float64)
    q1, q2 = c(s, u)
    assert q1.shape == q2.shape == (8, 1)
    assert q1.dtype == torch.float64
    assert not torch.allclose(q1, q2)


def test_replay_against_a_0_50_cm_level_range_gets_the_plcs_own_u_hat() -> None:
    """The PV range comes from the register map: a map whose level transmitter spans 0-50 cm
    makes the PLC's PID see 1 cm as 2 %, and the replay rebuilds the same (taking the range
    from the same map); assuming the built-in 0-100 cm would not."""
    from hc900 import builtin_map

    pv = builtin_map()["loop1.pv"].model_dump(mode="json")
    regmap = builtin_map().with_data({"tag": [{**pv, "lo": 0.0, "hi": 50.0}]})
    assert regmap.pv_span("loop1") == (0.0, 50.0)
    cfg = EmulatorConfig(
        seed=4,
        noise_cm=0.05,
        initial_level_cm=30.0,
        level=LoopConfig(kp=4, ki=0.05, kd=0.3, ktau=0.2, dt_s=1.0, sp=30),
    )
    e = ScanEngine(cfg, regmap)
    rows = record(e, 300, {20: 36.0, 150: 31.0})
    actor = PidActor(4.0, 0.05, 0.3, 0.2)
    want = np.array([r.u_hat for r in rows[1:]])[FILTER_WARMUP:]

    def rebuilt(span: tuple[float, float]) -> np.ndarray:
        obs, _, _ = observations(rows, dt=1.0, tf=0.1, pv_span=span)
        return actor(torch.tensor(obs)[:, None, :]).detach().numpy()[FILTER_WARMUP:, 0]

    assert rebuilt(regmap.pv_span("loop1")) == pytest.approx(want, abs=1e-6)
    assert np.max(np.abs(rebuilt((0.0, 100.0)) - want)) > 1.0  # the wrong units: % off
    assert e.image.values["loop1.sp_hi"] == 50.0  # the setpoint limit is the range's top
