"""Many rigs at once, in process: the soft-PLC's own scan (``twotank.cascade.scan``) on arrays.

Each of N tanks is a column: its plant coefficients, gains, setpoint, spans and state are arrays
of shape (N,), and one call of ``cascade.scan`` advances all of them by one scan, with the same
plant equations (``twotank.plant``) and the same PID law (``hc900.pid_law``) as the soft-PLC,
not copies of them. The one thing a batch holds differently is the sample line: a ring buffer
(``RingLine``) instead of a tuple, so that tanks of different dead times share one array.

The gains a batch runs are the ones a PLC would run after a Modbus write: through the HC900's
Gain/Reset/Rate registers in float32 (``plc_gains``). So a tuning found here is, to the bit, the
tuning the soft-PLC runs (``tests/twotank/test_batch.py`` ties the two: one tank, the same
evaluation, within 1e-6 cm).

``evaluate`` runs the paper's evaluation on every tank as ``hmi-client evaluate`` runs it on a
soft-PLC just started (from rest at the operating level, settled at the equivalent of 63 cm,
then steps to those of 60, 65, 60, 63 cm) and gives the metrics the HMI gives from recorded
data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from hc900 import Tuning
from hc900.pid_law import LoopGains, PidState
from hc900.registers import f32
from hc900.tuning import HC900Tuning
from loopmath.fopdt import StepData, StepModels, fit, fit_sopdt
from loopmath.metrics import MetricsError, StepMetrics, average, step_metrics
from twotank import cascade, plant
from twotank.cascade import LoopSettings, LoopState, RigSettings, RigState
from twotank.plant import PlantState
from twotank.tank import Tank

F64 = npt.NDArray[np.float64]

SCAN_S = 0.1  # the soft-PLC's default scan, s
_CHUNK = 1000  # scans per call of the compiled path
LEVEL_DT_S = 1.0  # the level loop's sample time, s
FLOW_DT_S = 0.1  # the flow loop's


try:  # the compiled path is numba's; without it the batch runs on numpy alone
    import numba  # noqa: F401

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a dependency; this is for a bare install
    _HAVE_NUMBA = False


def plc_gains(gains: Tuning) -> Tuning:
    """The gains a PLC runs after ``gains`` is written: Gain, Reset and Rate as float32."""
    hc = gains.to_hc900()
    return Tuning.from_hc900(HC900Tuning(gain=f32(hc.gain), reset=f32(hc.reset), rate=f32(hc.rate)),
                             ktau=f32(gains.ktau), tf=f32(gains.tf))  # fmt: skip


class RingLine:
    """The sample lines of a batch: a ring buffer of the last ``max(delays)`` values of every
    tank, tank i delivering what it took in ``delays[i]`` scans ago. ``pushed`` writes in
    place and returns the line itself (a batch's one mutable state, for speed)."""

    def __init__(self, delays: npt.NDArray[np.int64], initial: F64) -> None:
        self.delays = delays
        self.length = int(delays.max(initial=0)) + 1
        self.buf = np.tile(initial, (self.length, 1))
        self.k = 0
        self._cols = np.arange(len(delays))
        self._none = delays == 0

    def peek(self, now: Any) -> Any:
        if self.length == 1:
            return now
        held = self.buf[(self.k - self.delays) % self.length, self._cols]
        return np.where(self._none, now, held)

    def pushed(self, now: Any) -> RingLine:
        if self.length > 1:
            self.buf[self.k % self.length] = now
            self.k += 1
        return self


def _col(values: Any) -> Any:
    """Values of the tanks as one column (typed Any: it stands where one tank's float does)."""
    return np.asarray(values, dtype=np.float64)


def _stack(items: Sequence[Any]) -> Any:
    """NamedTuples of floats (nested) as one NamedTuple of arrays."""
    first = items[0]
    if isinstance(first, tuple) and hasattr(first, "_fields"):
        return type(first)(*(_stack([getattr(x, f) for x in items]) for f in first._fields))
    return _col(items)


@dataclass(frozen=True)
class Samples:
    """What the level loop sampled, one row a sample (1 s), a tank a column."""

    t_s: F64  # plant time of each sample, s
    pv: F64  # the measured level the loop saw (with noise), cm
    sp: F64  # the working setpoint, cm
    out: F64  # the loop's output, % of the flow span


class Batch:
    """N tanks, each in closed loop with its own level gains (the flow loop as found)."""

    def __init__(
        self,
        tanks: Sequence[Tank],
        gains: Sequence[Tuning],
        *,
        start_level_cm: Sequence[float] | None = None,
        noise: bool = False,
        seed: int = 0,
        dt: float = SCAN_S,
        engine: str = "jit",
    ) -> None:
        if engine not in ("jit", "numpy"):
            raise ValueError(f"engine: 'jit' or 'numpy', not {engine!r}")
        self.engine = engine if _HAVE_NUMBA or engine == "numpy" else "numpy"
        if not tanks or len(gains) != len(tanks):
            raise ValueError(f"need one tuning per tank: {len(tanks)} tanks, {len(gains)} tunings")
        self.tanks = list(tanks)
        self.n = len(tanks)
        self.dt = dt
        self.every = round(LEVEL_DT_S / dt)
        self.coeffs = plant.stacked(self.tanks)
        self.noise_sd = np.array([t.noise_cm for t in tanks]) if noise else np.zeros(self.n)
        self.rng = np.random.default_rng(seed)
        levels = [t.level_cm for t in tanks] if start_level_cm is None else list(start_level_cm)
        per_tank = [
            self._settings_of(t, plc_gains(g), sp)
            for t, g, sp in zip(tanks, gains, levels, strict=True)
        ]
        rests = [
            cascade.initial_state(s, lv, t, dt)
            for s, lv, t in zip(per_tank, levels, tanks, strict=True)
        ]
        self.settings = RigSettings(
            level=_stack_settings([s.level for s in per_tank]),
            flow=_stack_settings([s.flow for s in per_tank]),
            valve_pct=_col([t.valve_pct for t in tanks]),
            pump_run=True,
        )
        delays = np.array([cascade.delay_scans(t, dt) for t in tanks], dtype=np.int64)
        self.state = RigState(
            plant=_stack([r.plant for r in rests]),
            level=LoopState(_stack([r.level.pid for r in rests]),
                            _col([r.level.out for r in rests]), _col([r.level.wsp for r in rests])),
            flow=LoopState(_stack([r.flow.pid for r in rests]),
                           _col([r.flow.out for r in rests]), _col([r.flow.wsp for r in rests])),
            scan=0,
            line=RingLine(delays, np.array(levels, dtype=np.float64)),
        )  # fmt: skip

    @staticmethod
    def _settings_of(t: Tank, g: Tuning, sp: float) -> RigSettings:
        level = LoopSettings(
            gains=g.law(),
            every=round(LEVEL_DT_S / SCAN_S), sp=sp, auto=True, remote=False, manual_out=0.0,
            out_lo=0.0, out_hi=100.0, pv_lo=0.0, pv_hi=t.span_cm,
        )  # fmt: skip
        fg = cascade.FLOW_AS_FOUND
        flow = LoopSettings(
            gains=LoopGains(*(f32(v) for v in fg.law())), every=round(FLOW_DT_S / SCAN_S), sp=0.0,
            auto=True, remote=True, manual_out=0.0, out_lo=0.0, out_hi=100.0, pv_lo=0.0,
            pv_hi=t.flow_span_lpm,
        )  # fmt: skip
        return RigSettings(level, flow, t.valve_pct, True)

    # ----- what an operator changes ------------------------------------------------------
    def set_setpoint(self, sp_cm: Sequence[float] | F64) -> None:
        lv = self.settings.level._replace(sp=_col(sp_cm))
        self.settings = self.settings._replace(level=lv)

    def set_manual(self, out_pct: Sequence[float] | F64 | None) -> None:
        """Put every level loop in manual at ``out_pct`` (% of the flow span), or back in
        automatic (None) without a bump: the law tracks the output while in manual."""
        lv = self.settings.level
        if out_pct is None:
            lv = lv._replace(auto=True)
        else:
            lv = lv._replace(auto=False, manual_out=_col(out_pct))
        self.settings = self.settings._replace(level=lv)

    def set_valve(self, valve_pct: float | Sequence[float] | F64) -> None:
        """Open every outflow valve to ``valve_pct`` % (one value, or one a tank), as a write of
        ``plant.outflow_valve_pct`` does on the soft-PLC."""
        opening: Any = np.broadcast_to(_col(valve_pct), (self.n,)).copy()
        self.settings = self.settings._replace(valve_pct=opening)

    def set_flow_gain_factor(self, factor: float | Sequence[float] | F64) -> None:
        """The flow loop's Gain times ``factor`` (one value, or one a tank; Reset and Rate as
        they are), as the HMI's robustness condition writes it: ``loop2.gain`` read,
        multiplied, written in float32."""
        fg = cascade.FLOW_AS_FOUND
        hc = fg.to_hc900()
        factors = np.broadcast_to(np.asarray(factor, dtype=np.float64), (self.n,))
        per = [
            Tuning.from_hc900(HC900Tuning(gain=f32(f32(hc.gain) * float(f)), reset=f32(hc.reset),
                                   rate=f32(hc.rate)))
            for f in factors
        ]  # fmt: skip
        gains = LoopGains(_col([g.kp for g in per]), _col([g.ki for g in per]),
                          _col([g.kd for g in per]), _col([f32(fg.ktau)] * self.n),
                          _col([f32(fg.tf)] * self.n))  # fmt: skip
        self.settings = self.settings._replace(flow=self.settings.flow._replace(gains=gains))

    def set_gains(self, gains: Sequence[Tuning]) -> None:
        g = [plc_gains(x) for x in gains]
        old = self.settings.level.gains
        new = old._replace(
            kp=_col([x.kp for x in g]), ki=_col([x.ki for x in g]), kd=_col([x.kd for x in g]),
            ktau=_col([x.ktau for x in g]), tf=_col([x.tf for x in g]),
        )  # fmt: skip
        self.settings = self.settings._replace(level=self.settings.level._replace(gains=new))

    # ----- running -----------------------------------------------------------------------
    def run(self, seconds: float, *, record: bool = False) -> Samples | None:
        """Advance every tank by ``seconds`` of plant time; with ``record``, what the level
        loop sampled meanwhile. The compiled path (``twotank.jit``) where numba is installed
        (``engine``), else numpy's; the two give the same states (tests/twotank/test_batch.py)."""
        scans = round(seconds / self.dt)
        t0 = self.state.scan
        if self.engine == "jit":
            rows = []
            for done in range(0, scans, _CHUNK):  # noise drawn a chunk at a time: bounded memory
                rows.append(self._run_jit(min(_CHUNK, scans - done), record))
            pv, sp, out = (np.vstack([r[k] for r in rows]) if rows else np.empty((0, self.n))
                           for k in range(3))  # fmt: skip
        else:
            pv, sp, out = self._run_numpy(scans, record)
        if not record:
            return None
        t_s = (self._next_sample(t0) + self.every * np.arange(len(pv), dtype=np.float64)) * self.dt
        return Samples(t_s=t_s, pv=pv, sp=sp, out=out)

    def _next_sample(self, scan: int) -> int:
        """The first level-loop sample's scan at or after ``scan``."""
        return -(-scan // self.every) * self.every

    def _noise(self, scans: int) -> F64:
        """This run's measurement noise, (scans, N), or (0, N) for none (numpy's stream, one
        row a scan: the same draws on either path)."""
        if not np.any(self.noise_sd > 0):
            return np.empty((0, self.n))
        return self.rng.normal(0.0, 1.0, (scans, self.n)) * self.noise_sd

    def _run_numpy(self, scans: int, record: bool) -> tuple[F64, F64, F64]:
        rows: list[tuple[Any, Any, Any]] = []
        state, settings, c, dt = self.state, self.settings, self.coeffs, self.dt
        noise = self._noise(scans)
        zeros = np.zeros(self.n)
        for s in range(scans):
            sampled = state.scan % self.every == 0
            e = noise[s] if len(noise) else zeros
            if record and sampled:
                seen = state.line.peek(state.plant.meas_cm) + e
            state = cascade.scan(state, settings, dt, c, e)
            if record and sampled:
                rows.append((seen, state.level.wsp, state.level.out))
        self.state = state
        if not rows:
            return np.empty((0, self.n)), np.empty((0, self.n)), np.empty((0, self.n))
        pv, sp, out = (np.array([r[k] for r in rows], dtype=np.float64) for k in range(3))
        return pv, sp, out

    def _run_jit(self, scans: int, record: bool) -> tuple[F64, F64, F64]:
        from twotank import jit

        st, se = self.state, self.settings
        line = st.line
        assert isinstance(line, RingLine)
        rows = 0
        if record:
            rows = len(range(self._next_sample(st.scan), st.scan + scans, self.every))
        rec = [np.zeros((rows, self.n)) for _ in range(3)]
        arr = [np.ascontiguousarray(np.column_stack([np.broadcast_to(v, self.n) for v in t]))
               for t in (st.plant, st.level.pid, (st.level.out, st.level.wsp), st.flow.pid,
                         (st.flow.out, st.flow.wsp), se.level.gains, se.flow.gains,
                         self.coeffs)]  # fmt: skip
        x, lpid, lout, fpid, fout, gains, fgains, coeffs = arr
        jit._run(
            scans, st.scan, self.dt, self.every, se.flow.every, x, lpid, lout, fpid, fout,
            gains, np.broadcast_to(se.level.sp, self.n).astype(np.float64), bool(se.level.auto),
            np.broadcast_to(se.level.manual_out, self.n).astype(np.float64),
            np.asarray(se.level.pv_hi, dtype=np.float64),
            fgains,
            np.asarray(se.flow.pv_hi, dtype=np.float64),
            np.asarray(se.valve_pct, dtype=np.float64), coeffs, line.buf, line.k, line.delays,
            self._noise(scans), *rec,
        )  # fmt: skip
        if line.length > 1:
            line.k += scans
        self.state = RigState(
            plant=PlantState(*x.T.copy()), level=LoopState(PidState(*lpid.T.copy()),
            _col(lout[:, 0]), _col(lout[:, 1])), flow=LoopState(PidState(*fpid.T.copy()),
            _col(fout[:, 0]), _col(fout[:, 1])), scan=st.scan + scans, line=line,
        )  # fmt: skip
        return rec[0], rec[1], rec[2]

    @property
    def level_cm(self) -> F64:
        return np.asarray(self.state.plant.level_cm)


def _stack_settings(items: Sequence[LoopSettings]) -> LoopSettings:
    first = items[0]
    return LoopSettings(
        gains=_stack([s.gains for s in items]),
        every=first.every, sp=_col([s.sp for s in items]), auto=first.auto,
        remote=first.remote, manual_out=first.manual_out, out_lo=first.out_lo,
        out_hi=first.out_hi, pv_lo=first.pv_lo, pv_hi=_col([s.pv_hi for s in items]),
    )  # fmt: skip


@dataclass(frozen=True)
class Evaluated:
    """One tank's evaluation: the average over its four steps (the paper's table) and each."""

    average: dict[str, float]
    steps: list[StepMetrics]

    @property
    def iae(self) -> float:
        return self.average["iae"]

    @property
    def os_pct(self) -> float:
        return self.average["os_pct"]


def step_test(
    tanks: Sequence[Tank], *, rise_pct: float = 3.0, settle_s: float = 60.0,
    flow_gain_factor: float = 1.0,
) -> list[StepModels]:  # fmt: skip
    """The open-loop step test on every tank and the models fitted to each response
    (``loopmath.fopdt``: K in cm per % of the flow span, ``k_pct`` in the PID's units): the
    level loop in manual from rest at the operating level, its output stepped by what moves
    the level by ``rise_pct`` % of its span on the linearised plant (0.9 % on the paper's
    rig), each record 1.5 times the tank's level time constant; the flow loop's Gain times
    ``flow_gain_factor`` (the robustness condition's)."""
    b = Batch(tanks, [Tuning(kp=1.0, ki=0.0, kd=0.0)] * len(tanks))
    b.set_flow_gain_factor(flow_gain_factor)
    out0 = np.asarray(b.state.level.out, dtype=np.float64).copy()
    du = np.array([rise_pct / 100.0 * t.span_cm / t.level_gain() for t in tanks])
    b.set_manual(out0)
    b.run(settle_s)
    b.set_manual(out0 + du)
    hold = 1.5 * max(level_time_constant_s(t) for t in tanks)
    rec = b.run(hold, record=True)
    assert rec is not None
    models = []
    for i, t in enumerate(tanks):
        n = max(10, int(1.5 * level_time_constant_s(t) / LEVEL_DT_S))
        y = rec.pv[:n, i]
        t_s = np.arange(1, len(y) + 1, dtype=np.float64) * LEVEL_DT_S
        steps = [StepData(t_s, y, float(du[i]), t.level_cm)]
        first = fit(steps, pv_span=t.span_cm, units="cm")
        models.append(StepModels(first, fit_sopdt(steps, start=first)))
    return models


def level_time_constant_s(tank: Tank) -> float:
    """The level's linearised time constant at the operating level, s: 2 A l / q."""
    x = tank.steady_state(tank.level_cm, tank.valve_pct)
    area = math.pi * tank.r_tank_cm**2
    return 2.0 * area * tank.level_cm / (x.outflow_lpm * 1000.0 / 60.0)


class Condition(NamedTuple):
    """A changed plant a tuning is judged under: the paper's robustness conditions, as the
    HMI's ``robust-*`` experiments write them to a PLC."""

    name: str
    valve_pct: float | None = None  # the outflow valve's opening, %; None: the tank's own
    flow_gain_factor: float = 1.0  # the flow loop's Gain times this (Reset, Rate as found)

    def apply(self, b: Batch) -> None:
        if self.valve_pct is not None:
            b.set_valve(self.valve_pct)
        if self.flow_gain_factor != 1.0:
            b.set_flow_gain_factor(self.flow_gain_factor)


# the names are loopmath.robust.CONDITIONS's and hmi_client's ``evaluate --condition``'s
CONDITIONS = {
    "nominal": Condition("nominal"),
    "valve50": Condition("valve50", valve_pct=50.0),
    "flowkp50": Condition("flowkp50", flow_gain_factor=0.5),
}
PERTURBED_SETTLE_S = 900.0  # the HMI's: a changed plant settles this long before the steps
LOAD_VALVE_FACTOR = 0.7  # the load step: the outflow valve to 0.7 of its opening, then back
LOAD_HOLD_S = 1200.0  # plant s at each valve opening, at least (a few integral times)


def evaluate(
    tanks: Sequence[Tank],
    gains: Sequence[Tuning],
    *,
    condition: str = "nominal",
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    perturbed_settle_s: float = PERTURBED_SETTLE_S,
    noise: bool = False,
    seed: int = 0,
) -> list[Evaluated]:
    """The paper's evaluation of ``gains[i]`` on ``tanks[i]``, every tank at once, as
    ``hmi-client evaluate --condition`` runs it on a soft-PLC just started: from rest at the
    operating level, ``settle_s`` at the last setpoint, then (a robustness condition) the plant
    changed and ``perturbed_settle_s`` more, then ``hold_s`` at each setpoint; the metrics of
    each step as the HMI takes them (from the sample before the step, with its setpoint)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition: one of {', '.join(CONDITIONS)}, not {condition!r}")
    sps = np.array([t.evaluation_setpoints for t in tanks])  # (N, 4)
    b = Batch(tanks, gains, noise=noise, seed=seed)
    b.set_setpoint(sps[:, -1])
    if condition == "nominal":
        rec = b.run(settle_s, record=True)
    else:
        # the HMI writes the change as soon as it has read the settle's last sample: one scan
        # after that sample, which a plant change acts on at once (a setpoint waits for the
        # level loop's next sample)
        early = LEVEL_DT_S - b.dt
        b.run(settle_s - early)
        CONDITIONS[condition].apply(b)
        rec = b.run(perturbed_settle_s + early, record=True)
    per_tank: list[list[StepMetrics]] = [[] for _ in tanks]
    for k in range(sps.shape[1]):
        assert rec is not None
        before_pv, before_out = rec.pv[-1], rec.out[-1]
        b.set_setpoint(sps[:, k])
        rec = b.run(hold_s, record=True)
        assert rec is not None
        for i in range(b.n):
            y = np.concatenate([[before_pv[i]], rec.pv[:, i]])
            u = np.concatenate([[before_out[i]], rec.out[:, i]])
            try:
                per_tank[i].append(step_metrics(y, np.full(len(y), sps[i, k]), u, LEVEL_DT_S))
            except MetricsError:
                continue
    return [Evaluated(average(m), m) for m in per_tank]


def load_hold_s(tanks: Sequence[Tank]) -> float:
    """How long the load step holds each valve opening: ``LOAD_HOLD_S``, or four of the
    slowest tank's level time constants if longer."""
    return max(LOAD_HOLD_S, 4.0 * max(level_time_constant_s(t) for t in tanks))


def load_step(
    tanks: Sequence[Tank],
    gains: Sequence[Tuning],
    *,
    hold_s: float | None = None,
    noise: bool = False,
    seed: int = 0,
) -> list[float]:
    """The IAE (PV units x s: cm s) of a load step at a fixed setpoint, every tank at once:
    at rest at the evaluation's last setpoint (63 cm on the paper's rig), the outflow valve
    to ``LOAD_VALVE_FACTOR`` of its opening (100 -> 70 %) for ``hold_s``, then back for as
    long (default :func:`load_hold_s`); the error integrated over both. Each tuning's ktau and
    Tf are its tank's."""
    sp = np.array([t.evaluation_setpoints[-1] for t in tanks])
    b = Batch(tanks, gains, start_level_cm=list(sp), noise=noise, seed=seed)
    b.set_setpoint(sp)
    hold = load_hold_s(tanks) if hold_s is None else hold_s
    valve = np.array([t.valve_pct for t in tanks])
    iae = np.zeros(len(tanks))
    for opening in (valve * LOAD_VALVE_FACTOR, valve):
        b.set_valve(opening)
        rec = b.run(hold, record=True)
        assert rec is not None
        iae += np.sum(np.abs(rec.sp - rec.pv), axis=0) * LEVEL_DT_S
    return [float(v) for v in iae]
