"""The scan engine through its register image: what a client's writes do to the PLC."""

from __future__ import annotations

import itertools

import pytest

from hc900 import DataType, Table, encode_value
from plc_emulator.config import EmulatorConfig, LoopConfig
from plc_emulator.errors import ExceptionCode, RequestRejected
from plc_emulator.scan import ScanEngine, poll_window
from tests.plc_emulator.helpers import write_tag


def engine(**kw: object) -> ScanEngine:
    """The exact, noise-free rig unless a test asks for noise."""
    kw.setdefault("noise_cm", 0.0)
    return ScanEngine(EmulatorConfig(seed=3, **kw))  # type: ignore[arg-type]


def test_default_noise_is_the_level_transmitters_seeded_and_repeatable() -> None:
    from plc_emulator.config import NOISE_CM

    def pvs(seed: int) -> list[float]:
        e = ScanEngine(EmulatorConfig(seed=seed))  # the defaults: noise on
        out = []
        for _ in range(200):
            e.advance(10)
            out.append(e.image.values["sample.pv"])
        return out

    a, b, c = pvs(5), pvs(5), pvs(6)
    assert a == b and a != c  # bit for bit for a seed, another seed another sequence
    dev = [x - 60.0 for x in a]  # at rest at 60 cm: what moves is the noise
    assert sum(d * d for d in dev) / len(dev) == pytest.approx(NOISE_CM**2, rel=0.25)
    assert EmulatorConfig().noise_cm == NOISE_CM == 0.0075


def test_starts_at_rest_at_the_initial_level() -> None:
    e = engine()
    e.advance(3000)
    v = e.image.values
    assert v["loop1.pv"] == pytest.approx(60.0, abs=1e-9)
    assert v["plant.time_s"] == pytest.approx(300.0)
    assert v["plant.scan_count"] == 3000
    assert v["loop2.rsp"] == pytest.approx(v["loop1.out"] * 30.0 / 100.0)


def test_level_follows_a_setpoint_change() -> None:
    e = engine()
    write_tag(e.image, "loop1.wsp", 65.0)
    e.advance(6000)
    assert e.image.values["loop1.pv"] == pytest.approx(65.0, abs=0.01)
    assert e.image.values["loop1.wsp"] == 65.0


def test_level_loop_samples_once_a_second() -> None:
    e = engine()
    write_tag(e.image, "loop1.wsp", 62.0)
    outs = []
    for _ in range(30):
        e.advance(1)
        outs.append(e.image.values["loop1.out"])
    changes = [i for i in range(1, 30) if outs[i] != outs[i - 1]]
    assert changes == [10, 20]  # the first sample is scan 0 ... it sees the new SP at scan 10


def test_safe_gain_fallback_on_request() -> None:
    e = engine()
    write_tag(e.image, "loop1.gain", 9.0)
    write_tag(e.image, "lab.fallback", 1)
    e.advance(1)
    v = e.image.values
    assert v["loop1.gain"] == v["loop1.safe_gain"] == pytest.approx(4.0)
    assert v["lab.fallback"] == 0.0  # the command reads back off once applied
    assert v["lab.fallback_count"] == 1


def test_watchdog_trips_and_clears() -> None:
    e = engine(watchdog_s=5.0)
    write_tag(e.image, "loop1.gain", 9.0)
    e.advance(40)
    write_tag(e.image, "lab.heartbeat", 1.0)
    e.advance(40)  # 4 s after the heartbeat: still fine
    assert e.image.values["loop1.gain"] == pytest.approx(9.0)
    e.advance(20)  # 6 s: tripped
    v = e.image.values
    assert v["lab.watchdog_tripped"] == 1.0
    assert v["loop1.gain"] == pytest.approx(4.0)
    assert v["lab.fallback_count"] == 1
    e.advance(100)
    assert e.image.values["lab.fallback_count"] == 1  # trips once per silence
    write_tag(e.image, "lab.heartbeat", 2.0)
    e.advance(1)
    assert e.image.values["lab.watchdog_tripped"] == 0.0


def test_watchdog_off_by_default() -> None:
    e = engine()
    write_tag(e.image, "loop1.gain", 9.0)
    e.advance(5000)
    assert e.image.values["loop1.gain"] == pytest.approx(9.0)


def test_manual_output_and_bumpless_return_to_auto() -> None:
    e = engine()
    out0 = e.image.values["loop1.out"]
    with pytest.raises(RequestRejected, match="manual only") as rej:
        write_tag(e.image, "loop1.out", 50.0)
    assert rej.value.code is ExceptionCode.ILLEGAL_VALUE
    write_tag(e.image, "loop1.auto", 0)
    e.advance(5)
    assert e.image.values["loop1.out"] == pytest.approx(out0)  # auto -> manual holds the output
    write_tag(e.image, "loop1.out", out0 + 1.0)
    e.advance(100)
    assert e.image.values["loop1.out"] == pytest.approx(out0 + 1.0)
    write_tag(e.image, "loop1.auto", 1)
    e.advance(10)
    # back in auto: continues from the manual output (plus a little integral action), no kick
    assert abs(e.image.values["loop1.out"] - (out0 + 1.0)) < 0.5


@pytest.mark.parametrize(
    ("tag", "value", "reason"),
    [
        ("loop1.gain", float("nan"), "outside"),
        ("loop1.gain", float("inf"), "outside"),
        ("loop1.reset", 0.0, "outside"),
        ("loop1.wsp", 120.0, "outside"),
        ("loop1.out_lo", 100.0, "below out_hi"),
        ("loop1.dt_s", 0.25, "whole number"),
        ("loop2.rsp", 10.0, "wired"),
        ("plant.outflow_valve_pct", -1.0, "outside"),
    ],
)
def test_bad_writes_change_nothing(tag: str, value: float, reason: str) -> None:
    e = engine()
    before = dict(e.image.values)
    with pytest.raises(RequestRejected, match=reason) as rej:
        write_tag(e.image, tag, value)
    assert rej.value.code is ExceptionCode.ILLEGAL_VALUE
    assert e.image.values == before
    assert e.image.pending == []


def test_a_multi_tag_write_is_all_or_nothing() -> None:
    e = engine()
    before = dict(e.image.values)
    ktau, tf = e.image.map["loop1.ktau"], e.image.map["loop1.tf"]
    assert tf.address == ktau.end  # adjacent Variables
    words = encode_value(0.5, DataType.FLOAT32) + encode_value(2.0, DataType.FLOAT32)
    with pytest.raises(RequestRejected, match=r"loop1\.tf") as rej:
        e.image.write(Table.HOLDING, ktau.address, words)  # ktau fine, tf out of range
    assert rej.value.code is ExceptionCode.ILLEGAL_VALUE
    words = encode_value(5.0, DataType.FLOAT32) + encode_value(1.0, DataType.FLOAT32)
    with pytest.raises(RequestRejected, match="direction is read only") as rej:
        e.image.write(Table.HOLDING, 0x004C, words)  # gain fine, direction read only
    assert rej.value.code is ExceptionCode.ILLEGAL_ADDRESS
    assert e.image.values == before
    assert e.image.pending == []


def test_writes_to_read_only_and_unmapped_words_are_address_errors() -> None:
    e = engine()
    for address, words in [
        (0x0040, encode_value(1.0, DataType.FLOAT32)),
        (0x0048, [0, 0]),
        (0x004D, [0]),
        (0x4000, [0]),
    ]:
        with pytest.raises(RequestRejected) as rej:
            e.image.write(Table.HOLDING, address, words)
        assert rej.value.code is ExceptionCode.ILLEGAL_ADDRESS


def test_changing_the_level_sample_time() -> None:
    e = engine()
    write_tag(e.image, "loop1.dt_s", 2.0)
    e.advance(1)
    assert e.image.values["loop1.cycle_s"] == 2.0
    write_tag(e.image, "loop1.wsp", 61.0)
    outs = []
    for _ in range(45):
        e.advance(1)
        outs.append(e.image.values["loop1.out"])
    assert len({round(o, 12) for o in outs}) <= 4  # a new output every 20 scans only


def test_a_seed_makes_a_noisy_run_repeatable() -> None:
    def trace(seed: int) -> list[float]:
        e = ScanEngine(EmulatorConfig(seed=seed, noise_cm=0.3))
        write_tag(e.image, "loop1.wsp", 63.0)
        out = []
        for _ in range(300):
            e.advance(1)
            out.append(e.image.values["loop1.pv"])
        return out

    a, b, c = trace(11), trace(11), trace(12)
    assert a == b  # bit for bit
    assert a != c


def test_constrained_output_saturates() -> None:
    cfg = EmulatorConfig(
        seed=0, level=LoopConfig(kp=4, ki=4 / 60, kd=0.04, dt_s=1.0, sp=60, out_hi=40)
    )
    e = ScanEngine(cfg)
    write_tag(e.image, "loop1.wsp", 70.0)
    e.advance(200)
    assert e.image.values["loop1.out"] == 40.0


def test_sample_block_latches_each_level_loop_sample() -> None:
    e = engine()
    write_tag(e.image, "loop1.wsp", 62.0)
    seen = {}
    pv_before = e.image.values["loop1.pv"]
    for _ in range(35):
        sampling = e.state.scan % 10 == 0
        e.advance(1)
        v = e.image.values
        seen[v["sample.scan"]] = (v["sample.pv"], v["sample.sp"], v["sample.out"])
        if sampling:  # the sample is what the PLC read at the start of that scan
            assert v["sample.pv"] == pv_before
            assert v["sample.out"] == v["loop1.out"]
        pv_before = v["loop1.pv"]
    assert sorted(seen) == [0, 10, 20, 30]
    assert seen[10][1] == 62.0
    assert e.image.values["sample.gain"] == e.image.values["loop1.gain"]


def test_a_written_setpoint_reads_back_at_once() -> None:
    e = engine()
    e.advance(3)  # the next level-loop sample is 7 scans away
    write_tag(e.image, "loop1.wsp", 63.0)
    for _ in range(12):  # across a level-loop sample: never shows the old setpoint again
        e.advance(1)
        assert e.image.values["loop1.wsp"] == 63.0


def test_exploration_steps_are_seeded_and_leave_the_measurement_noise_alone() -> None:
    """``lab.explore_pct`` adds a seeded N(0, sd) step to each level-loop increment; its draws
    come from their own stream, so the level's noise is the same with it on or off."""

    def run(seed: int, sd: float) -> tuple[list[float], list[float]]:
        e = ScanEngine(EmulatorConfig(seed=seed))  # noise on
        write_tag(e.image, "lab.explore_pct", sd)
        outs, noise = [], []
        for _ in range(400):
            e.advance(1)
            noise.append(e._noise)
            if e.state.scan % 10 == 1:
                outs.append(e.image.values["sample.out"])
        return outs, noise

    quiet, noise0 = run(4, 0.0)
    a, noise_a = run(4, 0.5)
    b, _ = run(4, 0.5)
    c, _ = run(5, 0.5)
    assert a == b and a != c  # repeatable for a seed
    assert noise_a == noise0  # the measurement noise did not move
    steps = [y - x for x, y in itertools.pairwise(a)]
    quiet_steps = [y - x for x, y in itertools.pairwise(quiet)]
    assert max(abs(s) for s in quiet_steps) < 0.15  # at rest only kp times the noise moves u
    assert 0.3 < (sum(s * s for s in steps) / len(steps)) ** 0.5 < 0.8  # sd 0.5 and feedback
    e = engine()
    with pytest.raises(RequestRejected):
        write_tag(e.image, "lab.explore_pct", 6.0)  # beyond the tag's 0..5 %


def test_the_flow_loops_span_is_its_pv_range_in_the_map() -> None:
    """The flow PID computes in % of loop2.pv's lo..hi: a 0-60 L/min transmitter halves the
    flow loop's error in %, so its output's kick is half as large for the same step."""
    from hc900 import builtin_map

    def pump_after_step(regmap: object) -> float:
        e = ScanEngine(EmulatorConfig(seed=3, noise_cm=0.0), regmap)  # type: ignore[arg-type]
        e.advance(600)
        write_tag(e.image, "loop2.remote", 0.0)
        e.advance(1)
        start = e.image.values["loop2.out"]
        write_tag(e.image, "loop2.wsp", e.image.values["loop2.pv"] + 2.0)
        e.advance(1)  # the write lands and the flow loop takes one sample: its proportional kick
        return e.image.values["loop2.out"] - start

    built_in = builtin_map()
    assert built_in.pv_span("loop2") == (0.0, 30.0)
    pv = built_in["loop2.pv"].model_dump(mode="json")
    wide = built_in.with_data({"tag": [{**pv, "lo": 0.0, "hi": 60.0}]})
    e = ScanEngine(EmulatorConfig(seed=3, noise_cm=0.0), wide)
    assert e.image.values["loop2.sp_hi"] == 60.0
    narrow_move, wide_move = pump_after_step(built_in), pump_after_step(wide)
    assert narrow_move > 0 and wide_move == pytest.approx(narrow_move / 2, rel=0.05)


def test_a_write_to_lab_seed_reseeds_the_noise_from_the_next_scan() -> None:
    def pvs_after_reseed(seed: int, warmup: int) -> list[float]:
        e = ScanEngine(EmulatorConfig(seed=1))  # noise on
        write_tag(e.image, "loop1.auto", 0.0)  # in manual at rest the level stays at 60 cm
        e.advance(warmup)  # wherever the first stream has got to
        write_tag(e.image, "lab.seed", float(seed))
        out = []
        for _ in range(50):
            e.advance(10)
            out.append(e.image.values["sample.pv"] - 60.0)  # the noise alone
        assert e.image.values["lab.seed"] == seed and e.seed == seed
        return out

    assert pvs_after_reseed(7, 30) == pvs_after_reseed(7, 530)  # the stream starts again
    assert pvs_after_reseed(7, 30) != pvs_after_reseed(8, 30)
    assert ScanEngine(EmulatorConfig(seed=42)).image.values["lab.seed"] == 42


def test_a_rig_reset_puts_plant_and_loops_at_rest_and_the_scan_count_goes_on() -> None:
    e = engine()
    rest = e.state
    write_tag(e.image, "loop1.wsp", 65.0)
    e.advance(900)
    write_tag(e.image, "loop1.auto", 0.0)
    write_tag(e.image, "loop1.out", 80.0)  # a manual output far from the rest one
    e.advance(300)
    assert e.image.values["loop1.pv"] > 62.0
    write_tag(e.image, "loop1.wsp", 60.0)
    write_tag(e.image, "lab.reset_rig", 1.0)
    e.advance(1)
    assert e.state.scan == 1201  # not back to 0: the sample clock sees no PLC restart
    assert e.state.plant == rest.plant and e.state.level.pid == rest.level.pid
    assert e.image.values["lab.reset_rig"] == 0.0
    assert e.image.values["loop1.out"] == pytest.approx(rest.level.out)  # manual, bumpless
    e.advance(600)  # held there in manual
    assert e.image.values["loop1.pv"] == pytest.approx(60.0, abs=1e-6)
    with pytest.raises(RequestRejected):
        write_tag(e.image, "lab.reset_rig", 2.0)


def test_the_poll_window_leaves_a_realtime_scan_asleep_half_the_time() -> None:
    # normal scheduler: the last 5 ms awake (all of a shorter period)
    assert poll_window(0.1, realtime=False) == 0.005
    assert poll_window(0.002, realtime=False) == 0.002
    # SCHED_FIFO: at most 1.5 ms, and never more than half the period (the kernel throttles a
    # real-time task that never sleeps)
    assert poll_window(0.1, realtime=True) == 0.0015
    assert poll_window(0.002, realtime=True) == 0.001
