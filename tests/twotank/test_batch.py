"""The batched simulator against the soft-PLC: the same member, the same evaluation, the same
level (in process to 1e-6 cm; over Modbus to the float32 the wire carries)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hc900 import LoopTags, Tuning
from hmi_client.config import PlcConnection
from hmi_client.data import read_rows
from hmi_client.experiments import evaluate as hmi_evaluate
from hmi_client.experiments import load_step as hmi_load_step
from loopmath import robust
from loopmath.fopdt import StepModels
from loopmath.model import LoopModel
from plc_emulator.config import EmulatorConfig
from plc_emulator.scan import ScanEngine
from tests.plc_emulator.helpers import write_tag
from twotank import batch, best, family
from twotank.batch import Batch
from twotank.tank import Tank

# A member unlike the paper's rig in every way the family varies: a long sample line, a wide
# span, a slower pump loop, the valve part-closed.
MEMBER = Tank(
    r_tank_cm=14.0, r_pipe_cm=0.6, f_max_lpm=80.0, tau_p_s=2.5, tau_in_s=0.7, tau_out_s=3.1,
    tau_m_s=1.2, dead_time_s=7.3, valve_pct=70.0, noise_cm=0.0, span_cm=200.0, level_pct=45.0,
)  # fmt: skip
GAINS = Tuning(kp=3.0, ki=0.01, kd=6.0)


def _engine_evaluation(tank: Tank, gains: Tuning) -> np.ndarray:
    """The level every second through the evaluation, on the soft-PLC's own scan engine driven
    as the HMI drives it (gains and setpoints written to its registers)."""
    eng = ScanEngine(EmulatorConfig(plant=tank, noise_cm=0.0, seed=1))
    for tag, value in LoopTags.named("loop1").tuning_values(gains.to_hc900()).items():
        write_tag(eng.image, tag, value)
    levels = []
    sps = tank.evaluation_setpoints
    for sp, hold_s in [(sps[-1], 300.0)] + [(s, 240.0) for s in sps]:
        write_tag(eng.image, "loop1.wsp", sp)
        for _ in range(round(hold_s)):
            eng.advance(10)
            levels.append(eng.state.plant.level_cm)
    return np.array(levels)


def _batch_evaluation(tanks: list[Tank], gains: list[Tuning]) -> np.ndarray:
    b = Batch(tanks, gains)
    levels = []
    sps = np.array([t.evaluation_setpoints for t in tanks])
    for k, hold_s in [(-1, 300.0), (0, 240.0), (1, 240.0), (2, 240.0), (3, 240.0)]:
        b.set_setpoint(sps[:, k])
        for _ in range(round(hold_s)):
            b.run(1.0)
            levels.append(b.level_cm.copy())
    return np.array(levels)


def test_one_member_batched_is_the_soft_plcs_scan_to_a_micrometre() -> None:
    plc = _engine_evaluation(MEMBER, GAINS)
    # the member among others (the paper's rig, another tuning): a column is its own tank
    both = _batch_evaluation([Tank(noise_cm=0.0), MEMBER], [Tuning(kp=4, ki=0.05, kd=1), GAINS])
    assert len(plc) == 1260
    assert np.ptp(plc) > 8.0  # the steps moved the level: 5 % of a 200 cm span is 10 cm
    assert np.max(np.abs(both[:, 1] - plc)) < 1e-6


def test_the_compiled_path_is_the_numpy_path_to_the_bit() -> None:
    """numba's compilation of the same functions, against numpy's run of them: every tank of a
    family sample, noise on, a setpoint step and a change of gains midway."""
    tanks = family.sample(12, seed=2)
    gains = [Tuning(kp=1.0 + 0.5 * i, ki=0.004 * (i + 1), kd=float(i)) for i in range(12)]
    runs = []
    for engine in ("numpy", "jit"):
        b = Batch(tanks, gains, noise=True, seed=11, engine=engine)
        b.set_setpoint([t.setpoint(5.0) for t in tanks])
        first = b.run(150.0, record=True)
        b.set_gains(gains[::-1])
        second = b.run(150.3, record=True)
        assert first is not None and second is not None
        runs.append((first, second, b.state))
    (a1, a2, sa), (b1, b2, sb) = runs
    for x, y in ((a1, b1), (a2, b2)):
        assert np.array_equal(x.t_s, y.t_s)
        assert np.array_equal(x.pv, y.pv) and np.array_equal(x.out, y.out)
    assert np.array_equal(sa.plant.level_cm, sb.plant.level_cm)
    assert sa.scan == sb.scan == 3003


def test_each_tank_can_have_its_own_flow_gain_factor() -> None:
    """A factor a tank (pretraining perturbs each rollout's episodes apart) is, on each tank,
    that factor alone, on both engines."""
    tanks = family.sample(3, seed=1)
    gains = [Tuning(kp=3.0, ki=0.02, kd=0.0)] * 3

    def levels(factor: Any, engine: str) -> Any:
        b = Batch(tanks, gains, engine=engine)
        b.set_flow_gain_factor(factor)
        b.set_setpoint([t.setpoint(5.0) for t in tanks])
        rec = b.run(300.0, record=True)
        assert rec is not None
        return rec.pv

    for engine in ("numpy", "jit"):
        mixed = levels([0.5, 1.0, 0.5], engine)
        halved, nominal = levels(0.5, engine), levels(1.0, engine)
        assert np.array_equal(mixed[:, [0, 2]], halved[:, [0, 2]])
        assert np.array_equal(mixed[:, 1], nominal[:, 1])
        assert np.max(np.abs(halved[:, 1] - nominal[:, 1])) > 0.1  # the factor does something


def test_the_dead_time_delays_what_the_loop_sees() -> None:
    """With the sample line the loop sees its step response later, and reacts later."""
    lines = [MEMBER.model_copy(update={"dead_time_s": d}) for d in (0.0, 7.3, 15.0)]
    b = Batch(lines, [GAINS] * 3)
    b.set_setpoint([t.setpoint(5.0) for t in lines])
    rec = b.run(120.0, record=True)
    assert rec is not None
    moved = [int(np.argmax(np.abs(rec.pv[:, i] - rec.pv[0, i]) > 0.05)) for i in range(3)]
    assert moved[0] < moved[1] < moved[2]
    assert moved[2] - moved[0] == pytest.approx(15, abs=2)


def test_noise_is_seeded_and_off_by_default() -> None:
    t = [Tank(noise_cm=0.02)] * 2
    quiet = Batch(t, [GAINS] * 2).run(30.0, record=True)
    a = Batch(t, [GAINS] * 2, noise=True, seed=5).run(30.0, record=True)
    b = Batch(t, [GAINS] * 2, noise=True, seed=5).run(30.0, record=True)
    assert quiet is not None and a is not None and b is not None
    assert np.ptp(quiet.pv) < 1e-9
    assert np.array_equal(a.pv, b.pv)
    assert 0.01 < float(np.std(a.pv)) < 0.03


def test_a_batch_needs_a_tuning_per_tank() -> None:
    with pytest.raises(ValueError, match="need one tuning per tank: 2 tanks, 1 tunings"):
        Batch([Tank(), Tank()], [GAINS])


def test_the_batched_evaluation_is_hmi_client_evaluate_on_a_fresh_soft_plc(
    plc_process: Any, tmp_path: Path
) -> None:
    """The paper's evaluation over Modbus (the HMI's own procedure, a soft-PLC in lockstep at
    speed max serving a member file) and on the batch: the same samples to the float32 the
    wire carries, the same metrics."""
    member = MEMBER.model_copy(update={"span_cm": 100.0, "height_cm": 100.0, "level_pct": 55.0})
    path = tmp_path / "member.toml"
    path.write_text(member.as_toml(), encoding="utf-8")
    plc = plc_process("--speed", "max", "--start-held", "--noise-cm", "0", "--plant", str(path))
    conn = PlcConnection(port=plc.port, timeout_s=5.0)
    run = hmi_evaluate(conn, GAINS, tmp_path / "ev", setpoints=member.evaluation_setpoints)
    ev = asyncio.run(asyncio.wait_for(run, timeout=120))
    rows = read_rows(Path(ev.data_file))
    mine = batch.evaluate([member], [GAINS])[0]
    assert len(rows) == 1260 and len(mine.steps) == len(ev.steps) == 4
    for got, want in zip(mine.steps, ev.steps.values(), strict=True):
        assert got.iae == pytest.approx(want.iae, rel=1e-5)
        assert got.os_pct == pytest.approx(want.os_pct, abs=1e-3)
    assert mine.iae == pytest.approx(ev.average.iae, rel=1e-5)


@pytest.mark.parametrize("condition", ["valve50", "flowkp50"])
def test_a_robustness_condition_batched_is_hmi_client_evaluate_under_it(
    plc_process: Any, tmp_path: Path, condition: str
) -> None:
    """``hmi-client evaluate --condition`` over Modbus (the valve written, or the flow loop's
    Gain read, halved and written back) and the batch's condition: the same metrics."""
    plc = plc_process("--speed", "max", "--start-held", "--noise-cm", "0")
    conn = PlcConnection(port=plc.port, timeout_s=5.0)
    run = hmi_evaluate(conn, GAINS, tmp_path / "ev", condition=condition)
    ev = asyncio.run(asyncio.wait_for(run, timeout=180))
    mine = batch.evaluate([Tank(noise_cm=0.0)], [GAINS], condition=condition)[0]
    for got, want in zip(mine.steps, ev.steps.values(), strict=True):
        assert got.iae == pytest.approx(want.iae, rel=1e-4)
        assert got.os_pct == pytest.approx(want.os_pct, abs=1e-2)
    nominal = batch.evaluate([Tank(noise_cm=0.0)], [GAINS])[0]
    assert mine.iae != pytest.approx(nominal.iae, rel=0.01)  # the condition changed the plant


def test_an_unknown_condition_is_refused() -> None:
    with pytest.raises(ValueError, match="condition: one of nominal, valve50, flowkp50"):
        batch.evaluate([Tank()], [GAINS], condition="valve30")


def test_the_load_steps_integrated_error_is_the_output_move_over_ki() -> None:
    """For a PI loop the integrated error of a load equals the output's move over ki (% of
    the span; 1 cm is 1 % on the paper's rig), and without overshoot the IAE is its size: the
    load step's two halves are the valve's close and its reopening."""
    rig = Tank(noise_cm=0.0)
    slow = Tuning(kp=1.0, ki=0.004, kd=0.0)
    sp = rig.evaluation_setpoints[-1]
    b = Batch([rig], [slow], start_level_cm=[sp])
    u_before = float(np.ravel(b.state.level.out)[0])
    b.set_setpoint([sp])
    b.set_valve(rig.valve_pct * batch.LOAD_VALVE_FACTOR)
    hold = 4000.0  # settled: many of this slow tuning's closed-loop time constants
    rec = b.run(hold, record=True)
    assert rec is not None
    ie = float(np.sum(rec.sp - rec.pv)) * batch.LEVEL_DT_S
    u_after = float(rec.out[-1, 0])
    assert u_after < u_before - 5.0  # the valve closed: less inflow holds the level
    assert ie * slow.ki == pytest.approx(u_after - u_before, rel=1e-3)
    (iae,) = batch.load_step([rig], [slow], hold_s=hold)
    assert iae == pytest.approx(2 * abs(ie), rel=0.01)


def test_the_load_step_batched_is_the_hmis_over_modbus(plc_process: Any, tmp_path: Path) -> None:
    """The HMI's load-step schedule (the valve read, written to 0.7 of itself, then back) and
    the batch's: the same integrated error, from rest at 63 cm."""
    plc = plc_process("--speed", "max", "--start-held", "--noise-cm", "0")
    conn = PlcConnection(port=plc.port, timeout_s=5.0)
    g = Tuning(kp=3.0, ki=0.03, kd=6.0)
    run = hmi_load_step(conn, g, tmp_path / "load", hold_s=600.0, settle_s=3000.0)
    iae = asyncio.run(asyncio.wait_for(run, timeout=180))
    (mine,) = batch.load_step([Tank(noise_cm=0.0)], [g], hold_s=600.0)
    assert iae == pytest.approx(mine, rel=1e-4)
    rows = [r for r in read_rows(tmp_path / "load") if r.episode > 0]
    assert [r.valve_pct for r in (rows[0], rows[599], rows[600], rows[-1])] == [70, 70, 100, 100]


def _second_lag(m: StepModels) -> LoopModel:
    return LoopModel(k=m.sopdt.k_pct, tau=m.sopdt.tau, tau2=m.sopdt.tau2, theta=m.sopdt.theta)


def test_the_model_conditions_are_the_step_tests_refitted_under_each_condition() -> None:
    """``loopmath.robust.MODEL_CONDITIONS`` against the step test run under each condition on
    the rig and two held-out tanks: the valve at 50 % scales K and tau by v0 / 50 (2 on the
    rig, whose valve is open), the flow Gain halved adds about 8 s to the second lag."""
    tanks = [best.quiet(t) for t in family.heldout()[:3]]
    nominal = [_second_lag(m) for m in batch.step_test(tanks)]
    slow_flow = [_second_lag(m) for m in batch.step_test(tanks, flow_gain_factor=0.5)]
    for t, a, b in zip(tanks, nominal, slow_flow, strict=True):
        assert b.tau2 - a.tau2 == pytest.approx(robust.MODEL_CONDITIONS["flowkp50"].tau2_add_s,
                                                abs=1.0)  # fmt: skip
        assert (b.k, b.tau) == pytest.approx((a.k, a.tau), rel=0.01)
        assert abs(b.theta - a.theta) < 1.2
        half = _second_lag(batch.step_test([t.model_copy(update={"valve_pct": 50.0})])[0])
        f = t.valve_pct / 50.0
        assert (half.k / a.k, half.tau / a.tau) == pytest.approx((f, f), rel=0.02)
    rig, out = nominal[0], Tank().operating_out_pct
    cond = robust.MODEL_CONDITIONS["valve50"].apply(rig, out)[0]
    assert (cond.k / rig.k, cond.tau / rig.tau) == (2.0, 2.0)


def test_the_robust_score_on_the_rigs_model_is_the_batched_rigs() -> None:
    """For PI tunings (what the models agree on, docs/design-notes.md) the model's robust
    score under each condition is the batched rig's within 5 %."""
    rig = best.quiet(Tank())
    model = _second_lag(batch.step_test([rig])[0])
    out = rig.operating_out_pct
    for g in (Tuning(kp=2.909, ki=0.02385, kd=0.0), Tuning(kp=3.548, ki=0.01774, kd=0.0)):
        on_rig = best.robust_scores([(0, g)], [rig], [math.inf])[0]
        on_model = robust.model_score(g, model, out, math.inf)
        for c in robust.CONDITIONS:
            assert on_model.outcomes[c].iae == pytest.approx(on_rig.outcomes[c].iae, rel=0.05), c
