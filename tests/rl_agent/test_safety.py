"""What the agent may write: bounds, the trust region and the stability check (rl_agent.safety)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hc900 import Tuning, builtin_map
from labcore import config as labconfig
from loopmath.model import LoopModel
from loopmath.sensitivity import max_sensitivity
from rl_agent.config import AgentConfig
from rl_agent.safety import (
    clip_factor,
    clip_trust,
    explore,
    in_bounds,
    ms,
    ms_ladder,
    overshoot,
    safe_tuning,
    within_trust,
)


def G(kp: float, ki: float, kd: float) -> Tuning:
    return Tuning(kp=kp, ki=ki, kd=kd)

# Most cases below were seen with the settings of examples/agent-e1.toml (the paper's FOPDT model
# in the check, Ms <= 2, a refused step halved), and their numbers are that model's; DEFAULT is
# the configuration's own (the second-lag model, Ms <= 1.6, projection).
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "agent-e1.toml"
CFG = labconfig.load(AgentConfig, section="agent", path=EXAMPLE, overrides={})
DEFAULT = AgentConfig()
FLOOR = CFG.trust_floor


def test_the_pretrained_step_lets_kd_reach_a_derivative_time_of_the_new_kp() -> None:
    start = G(2.0, 2.0 / 60.0, 0.02)  # the paper's kp = 2 start: kd0 = 0.01 kp
    want = G(3.0, 0.005, 45.0)
    assert clip_factor(want, start, 4.0, FLOOR).kd == pytest.approx(0.02 * 4.0 + FLOOR[2])
    got = clip_factor(want, start, 4.0, FLOOR, td_s=12.0)
    assert got.kd == pytest.approx(12.0 * 3.0)  # kd/kp up to 12 s of the kp written
    assert got.kp == 3.0 and got.ki == pytest.approx(2.0 / 60.0 / 4.0 - FLOOR[1])  # the rest as before
    assert clip_factor(G(3.0, 0.005, 10.0), start, 4.0, FLOOR, td_s=12.0).kd == 10.0  # within: kept
    # the limit is on kp as clipped, not as proposed
    assert clip_factor(G(90.0, 0.005, 900.0), start, 4.0, FLOOR, td_s=12.0).kd == pytest.approx(12.0 * 8.05)
    # the trainer's write takes the configured derivative time
    v = safe_tuning(want, start, DEFAULT, dt=1.0, tf=0.1, factor=DEFAULT.pretrained_factor)
    assert v.gains.kd > 0.02 * DEFAULT.pretrained_factor + FLOOR[2]


@pytest.mark.parametrize("cfg", [CFG, DEFAULT], ids=["paper-fopdt", "second-lag"])
def test_ms_is_the_analysis_modules_for_the_configured_model(cfg: AgentConfig) -> None:
    g = G(2.997, 2.997 / 116.8, 0.0)
    m = cfg.model
    ref = max_sensitivity(kp=g.kp, ki=g.ki, kd=g.kd, k=m.k, tau=m.tau, theta=m.theta,
                          tau2=m.tau2)  # fmt: skip
    assert ms(g, m, dt=1.0, tf=0.1) == pytest.approx(ref, rel=1e-3)
    assert (m.tau2 > 0) == (cfg is DEFAULT)


@pytest.mark.parametrize("cfg", [CFG, DEFAULT], ids=["e1", "defaults"])
def test_the_unstable_tuning_an_agent_once_proposed_is_never_written(cfg: AgentConfig) -> None:
    # seen through `tanklab lab --init-kp 2`, seed 2: kp 1.50, ki 0.269 (from 0.033) oscillated
    in_force = G(1.6, 0.033, 0.02)
    bad = G(1.50, 0.269, 0.02)
    floor = cfg.trust_floor
    assert ms(bad, cfg.model, dt=1.0, tf=0.1) > cfg.max_ms
    v = safe_tuning(bad, in_force, cfg, dt=1.0, tf=0.1)
    assert v.ms <= cfg.max_ms and (v.refused >= 1 or v.clipped) and v.gains != bad
    assert within_trust(v.gains, in_force, cfg.trust_step, floor)
    assert v.gains.ki <= 0.033 * (1 + cfg.trust_step) + floor[1] + 1e-12
    # with a tighter stability limit than the proposal can meet, the step is backed off
    tight = CFG.model_copy(update={"max_ms": 1.5, "trust_step": 1.0})
    v2 = safe_tuning(bad, in_force, tight, dt=1.0, tf=0.1)
    assert (v2.refused >= 1 and v2.ms <= 1.5) or v2.gains == in_force


def test_a_tuning_that_cannot_be_made_stable_keeps_the_gains_in_force() -> None:
    in_force = G(3.0, 0.02, 0.0)
    cfg = CFG.model_copy(update={"max_ms": 1.01})  # nothing passes this
    v = safe_tuning(G(3.2, 0.021, 0.0), in_force, cfg, dt=1.0, tf=0.1)
    assert v.gains == in_force and v.refused == 6


PROJECT = CFG.model_copy(update={"stability_repair": "project"})  # the defaults' repair
HALVE = CFG.model_copy(update={"stability_repair": "halve"})


def _distance(a: Tuning, b: Tuning, in_force: Tuning) -> float:
    """In trust-region half-widths, the projection's metric."""
    half = [r * CFG.trust_step + f for r, f in zip(in_force.pid, CFG.trust_floor, strict=True)]
    return float(np.sqrt(sum(((x - y) / h) ** 2 for x, y, h in zip(a.pid, b.pid, half, strict=True))))


def test_a_step_across_the_stability_wall_is_projected_onto_it() -> None:
    # seen in bench.agent (seed 3 from kp = 4): the actor at the Ms wall with no derivative
    # asks for more kp and a little kd; halving keeps neither, the projection keeps the kd
    in_force = G(6.0, 0.02, 0.0)
    proposal = G(6.8, 0.02, 0.5)
    assert ms(proposal, CFG.model, dt=1.0, tf=0.1) > CFG.max_ms
    halved = safe_tuning(proposal, in_force, HALVE, dt=1.0, tf=0.1)
    near = safe_tuning(proposal, in_force, PROJECT, dt=1.0, tf=0.1)
    assert near.refused == 1 and CFG.max_ms - 0.01 <= near.ms <= CFG.max_ms
    assert in_bounds(near.gains, CFG.bounds)
    assert within_trust(near.gains, in_force, CFG.trust_step, FLOOR)
    assert _distance(near.gains, proposal, in_force) < _distance(halved.gains, proposal, in_force)
    assert near.gains.kd > halved.gains.kd and near.gains.kp > in_force.kp
    # a proposal that passes is written as it is, under either rule
    ok = G(6.1, 0.02, 1.0)
    assert safe_tuning(ok, in_force, PROJECT, dt=1.0, tf=0.1).gains == ok


def test_project_kd_scale_repairs_a_step_over_the_wall_with_derivative() -> None:
    # the defaults (second-lag model, Ms <= 1.6); the kd-collapse runs of bench.agent from kp = 2: on the wall at kp 5 with kd near its
    # floor, the actor asks for more kp; the repair keeps more of that kp and takes the rest in kd
    in_force = G(4.98, 0.0182, 0.5)
    proposal = G(5.6, 0.0182, 0.5)
    each_alike = DEFAULT.model_copy(update={"project_kd_scale": 1.0})
    alike = safe_tuning(proposal, in_force, each_alike, dt=1.0, tf=0.1)
    kd_first = DEFAULT  # project_kd_scale 3
    more_kd = safe_tuning(proposal, in_force, kd_first, dt=1.0, tf=0.1)
    for v in (alike, more_kd):
        assert v.refused == 1 and DEFAULT.max_ms - 0.01 <= v.ms <= DEFAULT.max_ms
        assert in_bounds(v.gains, DEFAULT.bounds)
        assert within_trust(v.gains, in_force, DEFAULT.trust_step, DEFAULT.trust_floor)
    assert DEFAULT.project_kd_scale == 3.0
    assert more_kd.gains.kd > 2 * alike.gains.kd and more_kd.gains.kp > alike.gains.kp
    assert alike.gains.kd == pytest.approx(1.18, abs=0.05)  # 1 s of kd per unit of kp pushed
    # a proposal that passes is written as it is: the scale is the repair's, not the check's
    ok = G(5.0, 0.0182, 2.0)
    assert safe_tuning(ok, in_force, kd_first, dt=1.0, tf=0.1).gains == ok
    with pytest.raises(ValueError, match="project_kd_scale"):
        AgentConfig(project_kd_scale=0.5)


def test_a_projection_that_finds_nothing_falls_back_to_halving(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from rl_agent import safety

    in_force = G(3.0, 0.02, 0.0)
    cfg = PROJECT.model_copy(update={"max_ms": 1.01})  # below every tuning's Ms
    monkeypatch.setattr(safety, "project_onto_limits", lambda *a, **k: None)
    v = safe_tuning(G(3.6, 0.025, 0.0), in_force, cfg, dt=1.0, tf=0.1)
    assert v.refused >= 1 and v.ms <= ms(in_force, cfg.model, dt=1.0, tf=0.1)
    assert in_force.kp <= v.gains.kp < 3.6  # a step halved towards the gains in force


def test_above_the_ms_limit_a_run_may_only_come_down() -> None:
    # seen in bench.robust: on held-out tanks the paper's start has Ms 2.5-5.6 against 1.6, and
    # a check against the limit alone refused every step, so TD3 kept its start for 15 episodes
    in_force = G(3.0, 0.02, 0.0)
    cfg = PROJECT.model_copy(update={"max_ms": 1.01})
    now = ms(in_force, cfg.model, dt=1.0, tf=0.1)
    assert now > 1.2
    down = G(2.5, 0.015, 0.0)
    assert ms(down, cfg.model, dt=1.0, tf=0.1) < now
    # it comes down as far as the step lets it: the lowest of the ladder's allowances that a
    # tuning passes, at or below the proposal's own Ms
    v = safe_tuning(down, in_force, cfg, dt=1.0, tf=0.1)
    assert v.ms <= ms(down, cfg.model, dt=1.0, tf=0.1) + 1e-9
    assert v.ms <= min(a for a in ms_ladder(cfg.max_ms, now) if a >= v.ms - 1e-3) + 1e-9
    up = safe_tuning(G(3.6, 0.025, 0.0), in_force, cfg, dt=1.0, tf=0.1)
    assert up.refused >= 1 and up.ms <= now + 1e-9  # no further above the limit than now
    assert ms_ladder(1.6, 1.5) == [] and ms_ladder(1.6, 2.0) == pytest.approx([1.75, 1.9375, 2.0])
    assert ms_ladder(1.6, math.inf)[-1] == math.inf and max(ms_ladder(1.6, math.inf)[:-1]) < 20


# held-out 4's step-test model, and the paper's start from kp = 4 scaled to it: unstable on it
HELDOUT4 = LoopModel(k=4.126, tau_s=221.38, theta_s=23.05, tau2_s=6.595)
START4 = G(3.3144, 0.05524, 0.03314)


def test_from_gains_unstable_on_the_model_an_unstable_proposal_is_brought_to_rest() -> None:
    # seen in bench.robust: the pretrained agent's first write on held-out 4 from kp = 4,
    # (3.78, 0.0106, 75.5), had a peak |S| of 2.56, below the start's 3.47, and was written;
    # both loops are unstable on the model, and that write ran 6 times the tank's robust best
    cfg = AgentConfig(model=HELDOUT4, max_ms=2.0)
    assert ms(START4, HELDOUT4, dt=1.0, tf=0.1) == math.inf
    wild = G(3.781, 0.01056, 75.45)
    assert ms(wild, HELDOUT4, dt=1.0, tf=0.1) == math.inf
    v = safe_tuning(wild, START4, cfg, dt=1.0, tf=0.1, factor=10.0)
    assert cfg.max_ms - 0.01 <= v.ms <= cfg.max_ms and v.refused >= 1
    assert v.gains.kp < 2.0 and v.gains.kd < 20.0  # near the robust best (1.83, 0.0061, 28.7)
    # TD3's step from there: scaled down to a stable loop beyond the trust region, not kept
    td3 = safe_tuning(wild, START4, cfg.model_copy(update={"max_ms": 1.6}), dt=1.0, tf=0.1)
    assert td3.ms <= 1.6 and td3.gains != START4


def _os(g: Tuning) -> float:
    return overshoot(g, CFG.model, dt=1.0, tf=0.1)


def test_a_ki_runaway_that_passes_ms_is_stopped_by_the_overshoot_check() -> None:
    # seen in `tanklab reproduce` with pw2 from kp = 2: ki walked to 0.095 at kp 4.94, kd 1.53;
    # Ms 1.9 let it through, the rig overshot by 39 %
    in_force = G(4.8, 0.076, 1.5)
    proposal = G(4.94, 0.095, 1.53)
    assert ms(proposal, CFG.model, dt=1.0, tf=0.1) <= CFG.max_ms and _os(proposal) > 30
    assert safe_tuning(proposal, in_force, PROJECT, dt=1.0, tf=0.1).gains == proposal
    in_force = G(5.0, 0.022, 1.5)  # 10 % OS or less
    assert _os(in_force) <= 10
    for repair in ("project", "halve"):
        cfg = CFG.model_copy(update={"max_os_pct": 10.0, "stability_repair": repair})
        v = safe_tuning(proposal, in_force, cfg, dt=1.0, tf=0.1)
        assert v.refused >= 1 and v.os_pct is not None and v.os_pct <= 10.0
        assert v.os_pct == pytest.approx(_os(v.gains)) and v.ms <= CFG.max_ms
        assert within_trust(v.gains, in_force, CFG.trust_step, FLOOR)
        assert in_bounds(v.gains, CFG.bounds)
    # the projection lands on the limit, not short of it
    near = safe_tuning(proposal, in_force, PROJECT.model_copy(update={"max_os_pct": 10.0}),
                       dt=1.0, tf=0.1)  # fmt: skip
    assert near.os_pct is not None and near.os_pct > 9.9


def test_above_the_overshoot_limit_a_run_may_only_come_down() -> None:
    # the paper's start from kp = 2 overshoots by about 25 %: a limit of 10 allows no more than
    # the gains in force, so steps that lower the overshoot pass and steps that raise it do not
    start = G(2.0, 2 / 60, 0.02)
    cfg = PROJECT.model_copy(update={"max_os_pct": 10.0})
    assert _os(start) > 20
    down = G(2.4, 2 / 60, 1.0)
    assert _os(down) < _os(start)
    assert safe_tuning(down, start, cfg, dt=1.0, tf=0.1).gains == down
    up = G(2.0, 0.04, 0.02)
    v = safe_tuning(up, start, cfg, dt=1.0, tf=0.1)
    assert v.refused == 1 and v.os_pct is not None and v.os_pct <= _os(start)
    # off (the defaults), neither Ms nor the gains change, and no overshoot is computed
    off = safe_tuning(up, start, PROJECT, dt=1.0, tf=0.1)
    assert off.gains == up and off.os_pct is None


gain = st.floats(min_value=1e-4, max_value=50.0, allow_nan=False)


@pytest.mark.parametrize(
    "cfg",
    [HALVE, PROJECT, PROJECT.model_copy(update={"max_os_pct": 10.0}), DEFAULT],
    ids=["halve", "project", "project-os", "defaults"],
)
@settings(max_examples=200, deadline=None)
@given(kp=gain, ki=gain, kd=gain, seed=st.integers(0, 2**31 - 1), std=st.floats(0.0, 1.0))
def test_exploration_never_leaves_bounds_trust_region_or_stability(
    cfg: AgentConfig, kp: float, ki: float, kd: float, seed: int, std: float
) -> None:
    in_force = G(4.0, 4 / 60, 0.04)
    cand = explore(G(kp, ki, kd), std, np.random.default_rng(seed))
    v = safe_tuning(cand, in_force, cfg, dt=1.0, tf=0.1)
    assert in_bounds(v.gains, cfg.bounds)
    assert within_trust(v.gains, in_force, cfg.trust_step, cfg.trust_floor)
    assert v.ms <= max(cfg.max_ms, ms(in_force, cfg.model, dt=1.0, tf=0.1)) + 1e-9
    assert v.ms == pytest.approx(ms(v.gains, cfg.model, dt=1.0, tf=0.1))
    if cfg.max_os_pct is not None:
        assert v.os_pct is not None and v.os_pct <= max(cfg.max_os_pct, _os(in_force)) + 1e-9
    builtin_map()["loop1.reset"].check(v.gains.to_hc900().reset)


def test_a_reset_below_what_the_controller_accepts_is_raised_to_its_floor() -> None:
    # seen in bench.agent (policy_delay 2, from kp = 2): a tuning of Reset 0.0185 repeats/min
    # (here kp 5.4, ki 0.00167), which the PLC's register map refuses (0.02-50): the run died
    in_force = G(5.0, 0.0018, 10.0)
    proposal = G(5.4, 0.00167, 10.0)
    reset = builtin_map()["loop1.reset"]
    with pytest.raises(ValueError, match=r"loop1\.reset"):
        reset.check(proposal.to_hc900().reset)
    v = safe_tuning(proposal, in_force, CFG, dt=1.0, tf=0.1)
    assert v.clipped and v.gains.kp == proposal.kp and v.gains.kd == proposal.kd
    hc = v.gains.to_hc900()
    assert reset.check(hc.reset) == pytest.approx(0.02, rel=1e-5)
    assert within_trust(v.gains, in_force, CFG.trust_step, FLOOR)
    assert not in_bounds(proposal, CFG.bounds) and in_bounds(v.gains, CFG.bounds)


def test_trust_region_is_relative_with_an_absolute_floor() -> None:
    ref = G(2.0, 0.01, 0.0)
    g = clip_trust(G(10.0, 0.0, 1.0), ref, 0.25, (0.05, 0.0005, 0.01))
    assert g.pid == pytest.approx((2.55, 0.0075 - 0.0005, 0.01))


def test_exploration_is_seeded_and_log_normal() -> None:
    a = [explore(G(1, 1, 1), 0.1, np.random.default_rng(3)) for _ in range(2)]
    assert a[0] == a[1]
    draws = np.log([explore(G(1, 1, 1), 0.1, np.random.default_rng(i)).pid for i in range(2000)])
    assert draws.mean() == pytest.approx(0.0, abs=0.01)
    assert draws.std() == pytest.approx(0.1, rel=0.05)


def test_kd_is_explored_in_seconds_when_asked_even_from_zero() -> None:
    # log-normal, a kd of 0 is never explored; with kd_std (s) it is, and never below 0
    mean = G(4.0, 0.02, 0.0)
    assert {explore(mean, 0.2, np.random.default_rng(i)).kd for i in range(50)} == {0.0}
    draws = [explore(mean, 0.2, np.random.default_rng(i), kd_std=2.0) for i in range(2000)]
    kd = np.array([g.kd for g in draws])
    assert kd.min() == 0.0 and (kd > 0).mean() == pytest.approx(0.5, abs=0.05)
    assert np.median(kd[kd > 0]) == pytest.approx(2.0 * 0.674, rel=0.1)  # half-normal median
    # kp and ki are drawn as before, from the same seed
    same = explore(mean, 0.2, np.random.default_rng(7))
    other = explore(mean, 0.2, np.random.default_rng(7), kd_std=2.0)
    assert (same.kp, same.ki) == (other.kp, other.ki)
