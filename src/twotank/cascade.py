"""The rig's control scheme as a pure scan: level loop cascaded onto the flow loop.

    loop 1 (level):  PV = measured level, output = flow setpoint in % of the flow span
    loop 2 (flow):   PV = inflow, remote SP = loop 1's output, output = pump speed %

Each loop runs on its own sample time, a whole number of scans (level loop every 1 s of plant
time, flow loop every scan by default); between samples its output holds. ``scan`` advances
the whole rig by one scan period and is what the soft-PLC's scan task calls.

The level transmitter reads the measured level through the sample line: ``dead_time_s`` of
transport delay, a whole number of scans, kept in the state as a delay line. ``scan`` runs on
floats (one rig) or on numpy arrays, a rig a column (``twotank.batch``), the settings' gains,
setpoints and plant coefficients then arrays too; the line is a tuple for one rig and a ring
buffer for a batch (``twotank.batch.RingLine``), the same two operations.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

from hc900 import Tuning
from hc900 import pid_law as pid
from hc900.pid_law import LoopGains, PidState
from twotank import plant
from twotank.plant import PlantInputs, PlantParams, PlantState, _Coeffs

# The flow controller "as found" on the paper's rig: kp 0.2, ki = kp/3, kd = 0.67 kp, Tf 0.1,
# ktau 0.1 (the soft-PLC's default flow loop, and every batch's).
FLOW_AS_FOUND = Tuning(kp=0.2, ki=0.2 / 3, kd=0.67 * 0.2, ktau=0.1, tf=0.1)


class LoopSettings(NamedTuple):
    """Operator-visible settings of one loop, in engineering units (for a batch, the gains'
    fields, ``sp`` and the PV span may be arrays, a rig an element)."""

    gains: LoopGains
    every: int  # sample time in scans
    sp: float  # local setpoint, PV units
    auto: bool
    remote: bool  # use the remote setpoint (cascade) instead of ``sp``
    manual_out: float  # output while in manual, %
    out_lo: float  # %
    out_hi: float  # %
    pv_lo: float  # PV span, PV units: the PID works in % of this span
    pv_hi: float


class RigSettings(NamedTuple):
    level: LoopSettings
    flow: LoopSettings
    valve_pct: float
    pump_run: bool


class LoopState(NamedTuple):
    pid: PidState
    out: float  # output held until the next sample, %
    wsp: float  # working setpoint, PV units


class DelayLine(Protocol):
    """A transport delay of a whole number of scans."""

    def peek(self, now: Any) -> Any:
        """What the line delivers in this scan: the value taken in ``delay`` scans ago (``now``
        itself for no delay)."""
        ...

    def pushed(self, now: Any) -> DelayLine:
        """The line after taking in this scan's value."""
        ...


class TupleLine(NamedTuple):
    """One rig's delay line: the last ``len(held)`` values, oldest first (immutable)."""

    held: tuple[float, ...]

    def peek(self, now: Any) -> Any:
        return self.held[0] if self.held else now

    def pushed(self, now: Any) -> TupleLine:
        return TupleLine((*self.held[1:], now)) if self.held else self


def delay_scans(params: PlantParams, dt: float) -> int:
    """The sample line's delay in whole scans of ``dt`` s."""
    return round(params.dead_time_s / dt)


class RigState(NamedTuple):
    plant: PlantState
    level: LoopState
    flow: LoopState
    scan: int  # scans completed
    line: DelayLine = TupleLine(())  # the sample line: the measured level, delayed

    def level_seen(self) -> Any:
        """The measured level the transmitter reads now, cm (the line's oldest value; no
        noise): what the level loop samples in this scan."""
        return self.line.peek(self.plant.meas_cm)


def _pct(value: float, lo: float, hi: float) -> float:
    return (value - lo) * 100.0 / (hi - lo)


def _loop_sample(
    loop: LoopState, s: LoopSettings, pv: float, remote_sp: float, dt: float, dither: float = 0.0
) -> LoopState:
    wsp = remote_sp if s.remote else s.sp
    y = _pct(pv, s.pv_lo, s.pv_hi)
    y_sp = _pct(wsp, s.pv_lo, s.pv_hi)
    if s.auto:
        state, out = pid.step(loop.pid, y, y_sp, s.gains, dt, s.out_lo, s.out_hi, dither)
    else:
        out = pid.limit(s.manual_out, s.out_lo, s.out_hi)
        state = pid.track(loop.pid, y, y_sp, out, dt, s.gains.tf)
    return LoopState(state, out, wsp)


def initial_state(
    settings: RigSettings, level_cm: float, params: PlantParams, dt: float = 0.1
) -> RigState:
    """The rig at rest at ``level_cm`` with both loops holding it there (and the sample line
    full of it: ``dt`` is the scan, s)."""
    x = params.steady_state(level_cm, settings.valve_pct)
    fl = settings.flow
    flow_out = x.pump_pct
    flow_sp_pct = _pct(x.inflow_lpm, fl.pv_lo, fl.pv_hi)
    lv = settings.level
    level_y = _pct(level_cm, lv.pv_lo, lv.pv_hi)
    level_sp = level_cm if lv.auto and not lv.remote else lv.sp
    return RigState(
        plant=x,
        level=LoopState(
            pid.initial_state(level_y, _pct(level_sp, lv.pv_lo, lv.pv_hi), flow_sp_pct),
            flow_sp_pct,
            level_sp,
        ),
        flow=LoopState(
            pid.initial_state(flow_sp_pct, flow_sp_pct, flow_out), flow_out, x.inflow_lpm
        ),
        scan=0,
        line=TupleLine((level_cm,) * delay_scans(params, dt)),
    )


def flow_sp_from_level_out(out_pct: float, flow: LoopSettings) -> float:
    """Loop 1's output (% of the flow span) as loop 2's remote setpoint in L/min."""
    return flow.pv_lo + out_pct * (flow.pv_hi - flow.pv_lo) / 100.0


def scan(
    state: RigState,
    settings: RigSettings,
    dt: float,
    params: PlantParams | _Coeffs,
    noise_cm: Any = 0.0,
    dither: Any = 0.0,
) -> RigState:
    """One scan of ``dt`` seconds: sample the loops that are due, then advance the plant.

    ``noise_cm`` is added to the level measurement the level loop sees in this scan, ``dither``
    (%) to the level loop's output increment if it samples in this scan (in automatic).
    """
    x = state.plant
    seen, line = state.line.peek(x.meas_cm), state.line.pushed(x.meas_cm)
    x, level, flow = advance(
        x, state.level, state.flow, state.scan, settings, dt, params, seen + noise_cm, dither
    )
    return RigState(x, level, flow, state.scan + 1, line)


def advance(
    x: PlantState,
    level: LoopState,
    flow: LoopState,
    n: int,
    settings: RigSettings,
    dt: float,
    params: PlantParams | _Coeffs,
    level_pv: Any,
    dither: Any = 0.0,
) -> tuple[PlantState, LoopState, LoopState]:
    """Scan ``n`` of the rig, the level transmitter reading ``level_pv`` (cm): the loops due
    sample, then the plant advances ``dt``. ``scan`` around it keeps the sample line; the
    batch's compiled path (``twotank.jit``) calls it for each tank with a line of its own."""
    lv, fl = settings.level, settings.flow
    if n % lv.every == 0:
        level = _loop_sample(level, lv, level_pv, lv.sp, lv.every * dt, dither)
    if n % fl.every == 0:
        flow_rsp = flow_sp_from_level_out(level.out, fl)
        flow = _loop_sample(flow, fl, x.inflow_lpm, flow_rsp, fl.every * dt)
    pump_cmd = flow.out if settings.pump_run else 0.0
    x = plant.step(x, PlantInputs(pump_cmd, settings.valve_pct), dt, params)
    return x, level, flow
