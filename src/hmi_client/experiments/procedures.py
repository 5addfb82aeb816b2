"""The study's procedures on the PLC, each one schedule in one runner session: the paper's
evaluation (nominal or under a robustness condition), the load step, the searches for gains
(the oracle, nominal or robust, and Bayesian optimisation), the open-loop step test with its
FOPDT fit, and the relay test."""

from __future__ import annotations

import json
import math
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import numpy as np

from hc900 import LoopTags, Tuning
from hmi_client import data
from hmi_client.analysis.evaluation import (
    Evaluation,
    Metrics,
    StepResult,
    episode_metrics,
)
from hmi_client.analysis.step_data import steps_from_rows
from hmi_client.clock import level_loop_law
from hmi_client.config import PlcConnection
from hmi_client.experiments.presets import (
    CONDITIONS,
    LOAD_HOLD_S,
    PERTURBED_SETTLE_S,
    preset,
)
from hmi_client.experiments.runner import ExperimentRunner, RunSummary
from hmi_client.experiments.schema import Experiment, ExperimentError, Phase, Sine, Supervisor
from hmi_client.tags import TagClient, register_map
from loopmath.fopdt import StepModels, fit, fit_sopdt
from loopmath.gain_search import GainSearch, Trial, search
from loopmath.metrics import average
from loopmath.oracle import Evaluated, Oracle
from loopmath.relay import LimitCycle
from loopmath.robust import (
    MAX_OS_PCT,
    MEASURED_LOAD_RTOL,
    MEASURED_OS_TOL,
    Outcome,
    RobustScore,
)
from loopmath.sine_test import SinePoint, peak, setpoint_amplitude, sine_point, snapped

T = TypeVar("T", Trial, Evaluated)  # a search's trial: a row of its search.csv


async def run_schedule(conn: PlcConnection, exp: Experiment, out_dir: Path) -> RunSummary:
    """``exp`` in one session on the PLC at ``conn``, recorded in ``out_dir``."""
    return await ExperimentRunner(TagClient(conn), exp, out_dir).run()


async def evaluate(
    conn: PlcConnection,
    gains: Tuning | None,
    out_dir: Path,
    *,
    condition: str = "nominal",
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    perturbed_settle_s: float = PERTURBED_SETTLE_S,
    release: bool = True,
    setpoints: list[float] | None = None,
) -> Evaluation:
    """Run the paper's evaluation sequence (60, 65, 60, 63 cm, or ``setpoints``: another tank's
    equivalents, ``twotank.tank.Tank.evaluation_setpoints``) with ``gains`` under a condition
    (nominal, valve50, flowkp50: applied, then settled under for ``perturbed_settle_s``) and
    return per-step and averaged metrics."""
    if condition not in CONDITIONS:
        raise ExperimentError(
            f"unknown condition {condition!r}; choose from {', '.join(CONDITIONS)}"
        )
    kw: dict[str, Any] = (
        {"perturbed_settle_s": perturbed_settle_s} if condition != "nominal" else {}
    )
    if setpoints is not None:
        kw["setpoints"] = setpoints
    exp = preset(CONDITIONS[condition], hold_s=hold_s, settle_s=settle_s, release=release, **kw)
    if gains is not None:
        exp = exp.model_copy(update={"gains": gains})
    summary = await run_schedule(conn, exp, out_dir)
    # the run's own file (a directory holding an earlier run was refused by the runner)
    rows = data.read_rows(summary.data_file)
    per_step = episode_metrics(rows)
    return Evaluation(
        condition=condition,
        gains=gains,
        steps={ep: StepResult(**m.as_dict()) for ep, m in per_step.items()},
        average=Metrics.of(average(list(per_step.values()))),
        data_file=str(summary.data_file),
    )


def trial_history(out_dir: Path, on_trial: Callable[[T], None] | None) -> Callable[[T], None]:
    """Each trial as a row of ``out_dir/search.csv`` (the header with the first), then
    ``on_trial``."""

    def record(t: T) -> None:
        row = t.as_dict()
        out_dir.mkdir(parents=True, exist_ok=True)
        with open(out_dir / "search.csv", "a" if t.number > 1 else "w", encoding="utf-8") as f:
            if t.number == 1:
                f.write(",".join(row) + "\n")
            f.write(",".join(str(v) for v in row.values()) + "\n")
        if on_trial is not None:
            on_trial(t)

    return record


def _objective(
    conn: PlcConnection, out_dir: Path, **kw: Any
) -> Callable[[Tuning], Awaitable[tuple[float, float]]]:
    """The paper's evaluation of a tuning on the PLC, recorded as ``out_dir/trial-NNN``."""
    count = 0

    async def objective(g: Tuning) -> tuple[float, float]:
        nonlocal count
        count += 1
        r = await evaluate(conn, g, out_dir / f"trial-{count:03d}", **kw)
        return r.average.iae, r.average.os_pct

    return objective


async def search_gains(
    conn: PlcConnection,
    out_dir: Path,
    *,
    budget: int,
    max_os: float = 8.0,
    seed: int = 0,
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    start: list[Tuning] | None = None,
    release: bool = True,
    on_trial: Callable[[Trial], None] | None = None,
    setpoints: list[float] | None = None,
) -> GainSearch:
    """Bayesian optimisation of the level loop's gains through the paper's evaluation sequence
    on the PLC (``loopmath.gain_search``): ``budget`` evaluations, each recorded in
    ``out_dir/trial-NNN``, the history in ``out_dir/search.csv``; the objective is the
    evaluation's normalised IAE with %OS <= ``max_os``."""
    objective = _objective(conn, out_dir, hold_s=hold_s, settle_s=settle_s, release=release,
                           setpoints=setpoints)  # fmt: skip
    return await search(
        objective, budget, max_os=max_os, seed=seed, start=start or [],
        on_trial=trial_history(out_dir, on_trial),
    )  # fmt: skip


async def find_best(
    conn: PlcConnection,
    out_dir: Path,
    *,
    starts: list[Tuning],
    budget: int = 80,
    max_os: float = 8.0,
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    release: bool = True,
    on_trial: Callable[[Evaluated], None] | None = None,
    setpoints: list[float] | None = None,
) -> Oracle:
    """The oracle on the PLC (``loopmath.oracle``): the best PID this loop allows with
    %OS <= ``max_os``, from ``starts`` (``starts_from_models`` of a step test, the tuning in
    force), in at most ``budget`` evaluations of the paper's sequence, each recorded in
    ``out_dir/trial-NNN``, the history in ``out_dir/search.csv``."""
    objective = _objective(conn, out_dir, hold_s=hold_s, settle_s=settle_s, release=release,
                           setpoints=setpoints)  # fmt: skip
    record = trial_history(out_dir, on_trial)
    oracle = Oracle(budget=budget, max_os=max_os, starts=starts)
    while not oracle.done:
        g = oracle.ask()
        iae, os_pct = await objective(g)
        record(oracle.tell(g, iae, os_pct))
    return oracle


async def load_step(
    conn: PlcConnection,
    gains: Tuning | None,
    out_dir: Path,
    *,
    hold_s: float = LOAD_HOLD_S,
    settle_s: float = PERTURBED_SETTLE_S,
    setpoint: float | None = None,
    release: bool = True,
) -> float:
    """The load step with ``gains`` (None: those in force), recorded in ``out_dir``: settled
    at ``setpoint`` (default the evaluation's last, 63 cm) for ``settle_s`` (a slow tuning's
    few integral times: the load meets a loop at rest), the outflow valve to 0.7 of its
    opening for ``hold_s``, then back for as long. Returns the IAE over both (PV units x s)."""
    kw: dict[str, Any] = {} if setpoint is None else {"setpoint": setpoint}
    exp = preset("load-step", hold_s=hold_s, settle_s=settle_s, release=release, **kw)
    if gains is not None:
        exp = exp.model_copy(update={"gains": gains})
    summary = await run_schedule(conn, exp, out_dir)
    rows = [r for r in data.read_rows(summary.data_file) if r.episode > 0]
    if len(rows) < 2:
        raise ExperimentError(f"the load step recorded {len(rows)} samples in {out_dir}")
    dt = float(np.median(np.diff([r.plant_time_s for r in rows])))
    return float(sum(abs(r.sp - r.pv) for r in rows) * dt)


async def robust_score(
    conn: PlcConnection,
    gains: Tuning,
    out_dir: Path,
    *,
    load_limit: float,
    iae_limits: Mapping[str, float] | None = None,
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    perturbed_settle_s: float = PERTURBED_SETTLE_S,
    load_hold_s: float = LOAD_HOLD_S,
    release: bool = True,
    setpoints: list[float] | None = None,
) -> RobustScore:
    """``gains``' robust score on the PLC (``loopmath.robust``): the evaluation under each
    condition (``out_dir/CONDITION``) and the load step (``out_dir/load``), against the
    reference's load IAE ``load_limit`` and, if given, its IAE under each condition
    (``iae_limits``); ``out_dir/score.json`` holds it."""
    outcomes: dict[str, Outcome] = {}
    for c in CONDITIONS:
        r = await evaluate(
            conn, gains, out_dir / c, condition=c, hold_s=hold_s, settle_s=settle_s,
            perturbed_settle_s=perturbed_settle_s, release=release, setpoints=setpoints,
        )  # fmt: skip
        outcomes[c] = Outcome(r.average.iae, r.average.os_pct)
    sp = None if setpoints is None else setpoints[-1]
    load = await load_step(conn, gains, out_dir / "load", hold_s=load_hold_s,
                           settle_s=perturbed_settle_s, setpoint=sp, release=release)  # fmt: skip
    score = RobustScore(outcomes, load, load_limit, load_rtol=MEASURED_LOAD_RTOL,
                        os_tol=MEASURED_OS_TOL, iae_limits=iae_limits)  # fmt: skip
    (out_dir / "score.json").write_text(
        json.dumps({"gains": gains.pid_dict(), **score.as_dict()}, indent=2), encoding="utf-8"
    )
    return score


class RobustBest(NamedTuple):
    """The robust oracle's search on the PLC, with what it was judged against."""

    oracle: Oracle
    reference: Tuning  # the reference tuning (SIMC)
    load_limit: float  # its load IAE, PV units x s
    iae_limits: dict[str, float]  # its IAE under each condition (the caps)
    scores: dict[int, RobustScore]  # each trial's, by trial number


async def find_best_robust(
    conn: PlcConnection,
    out_dir: Path,
    *,
    reference: Tuning,
    starts: list[Tuning],
    budget: int = 40,
    restarts: int = 1,
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    perturbed_settle_s: float = PERTURBED_SETTLE_S,
    load_hold_s: float = LOAD_HOLD_S,
    release: bool = True,
    on_trial: Callable[[Evaluated], None] | None = None,
    setpoints: list[float] | None = None,
) -> RobustBest:
    """The oracle on the robust merit, on the PLC: each trial is the evaluation under the
    three conditions and the load step (``robust_score``, in ``out_dir/trial-NNN``), its IAE
    the mean over the conditions, its constraints the overshoot limits, a load IAE and an IAE
    under each condition no worse than ``reference``'s ("no worse than SIMC Tc = 20 under any
    single condition"; its own robust score, run first, in ``out_dir/reference``). ``starts`` first
    (``loopmath.robust.robust_starts``), then compass searches (``restarts`` more from the
    next-best starts) to ``budget`` trials; the history in ``out_dir/search.csv``."""
    ref = await robust_score(
        conn, reference, out_dir / "reference", load_limit=math.inf, hold_s=hold_s,
        settle_s=settle_s, perturbed_settle_s=perturbed_settle_s, load_hold_s=load_hold_s,
        release=release, setpoints=setpoints,
    )  # fmt: skip
    limit, caps = ref.load_iae, {c: ref.outcomes[c].iae for c in CONDITIONS}
    record = trial_history(out_dir, on_trial)
    oracle = Oracle(budget=budget, max_os=MAX_OS_PCT["nominal"], starts=starts, restarts=restarts)
    scores: dict[int, RobustScore] = {}
    while not oracle.done:
        g = oracle.ask()
        n = len(oracle.trials) + 1
        sc = await robust_score(
            conn, g, out_dir / f"trial-{n:03d}", load_limit=limit, iae_limits=caps, hold_s=hold_s,
            settle_s=settle_s, perturbed_settle_s=perturbed_settle_s, load_hold_s=load_hold_s,
            release=release, setpoints=setpoints,
        )  # fmt: skip
        t = oracle.tell(g, sc.merit, sc.worst_os_pct, excess=sc.excess)
        scores[t.number] = sc
        record(t)
    return RobustBest(oracle, reference, limit, caps, scores)


class Sensitivity(NamedTuple):
    """What ``sensitivity_test`` measured: |S| at each frequency, for the tuning in force."""

    points: list[SinePoint]
    gains: Tuning  # the level loop's, as the PLC held them
    dt: float  # its sample time, s
    tf: float  # its derivative filter
    setpoint: float  # PV units
    data_file: Path

    @property
    def ms(self) -> SinePoint:
        """The largest |S| measured (Ms, with its error)."""
        return peak(self.points)


async def sensitivity_test(
    conn: PlcConnection,
    out_dir: Path,
    *,
    freqs: list[float],
    amp_out: float,
    band: float,
    setpoint: float | None = None,
    settle_periods: int = 2,
    periods: int = 4,
    settle_s: float = 300.0,
    release: bool = True,
) -> Sensitivity:
    """The loop's |S(jw)| measured live (``loopmath.sine_test``): loop 1 in automatic with the
    tuning in force, its setpoint a sine about ``setpoint`` (default: the one in force) at each
    of ``freqs`` (rad/s, snapped to whole samples per period) in turn, sized for an output
    sine of about ``amp_out`` %; ``settle_periods`` periods of transient, then ``periods``
    measured. Stops (SineAborted, the setpoint restored) if the PV leaves ``band`` PV units of
    the setpoint or the output meets a limit. Recorded in ``out_dir``."""
    if not freqs:
        raise ExperimentError("a sensitivity test needs at least one frequency")
    if not 0 < amp_out <= 10:
        raise ExperimentError(f"the output's amplitude must be in (0, 10] %, not {amp_out:g}")
    async with TagClient(conn) as plc:
        tags = LoopTags.named("loop1")
        gains = await plc.read_tuning(loop=tags.n)
        dt, _, tf = await level_loop_law(plc)
        lo, hi = plc.map.pv_span("loop1")
        sp = (await plc.read("loop1.wsp"))["loop1.wsp"] if setpoint is None else setpoint
    span = hi - lo
    phases = []
    snaps = [snapped(w, dt) for w in freqs]
    for w, _ in snaps:
        amp = setpoint_amplitude(amp_out, w, kp=gains.kp, ki=gains.ki, dt=dt) * span / 100.0
        phases.append(Phase(
            name=f"sine {w:.4g} rad/s", setpoints=[sp], training=False,
            sine=Sine(w=w, amplitude=amp, settle_periods=settle_periods, periods=periods,
                      band=band),
        ))  # fmt: skip
    exp = Experiment(name="sensitivity", initial_sp=sp, settle_s=settle_s, phases=phases,
                     supervisor=Supervisor(enabled=False), release=release)  # fmt: skip
    summary = await run_schedule(conn, exp, out_dir)
    rows = data.read_rows(summary.data_file)
    points = []
    for (w, per), ep in zip(snaps, summary.episodes, strict=True):
        mine = [r for r in rows if r.episode == ep.episode][-periods * per :]
        points.append(sine_point(
            [(r.pv - lo) * 100.0 / span for r in mine], [r.out for r in mine], w=w, dt=dt,
            per_period=per, kp=gains.kp, ki=gains.ki, kd=gains.kd, tf=tf,
        ))  # fmt: skip
    return Sensitivity(points, gains, dt, tf, sp, summary.data_file)


async def run_step_test(
    conn: PlcConnection,
    out_dir: Path,
    *,
    du: float = 2.0,
    hold_s: float = 1200.0,
    release: bool = True,
) -> StepModels:
    """Open-loop steps of loop 1's output (+du, back, -du, back) from rest at 60 cm, recorded
    in ``out_dir``; returns the models fitted to them (raises FitError if it cannot)."""
    exp = preset("step-test", du=du, hold_s=hold_s, release=release)
    summary = await run_schedule(conn, exp, out_dir)
    steps = steps_from_rows(data.read_rows(summary.data_file))  # this run's file only
    regmap = register_map(conn)  # the PV's range and units, which K is in
    lo, hi = regmap.pv_span("loop1")
    first = fit(steps, pv_span=hi - lo, units=regmap.pv_unit("loop1"))
    return StepModels(first, fit_sopdt(steps, start=first))


async def relay_test(
    conn: PlcConnection,
    out_dir: Path,
    *,
    sp: float = 60.0,
    d: float = 5.0,
    hysteresis: float = 0.1,
    settle_s: float = 300.0,
    max_s: float = 3600.0,
    min_cycles: int = 4,
    release: bool = True,
) -> LimitCycle:
    """Accutune-style relay test on the level loop (the ``relay`` preset): settled at ``sp``,
    loop 1 in manual, its output switched between u0 + d and u0 - d as the level crosses ``sp``
    (with ``hysteresis`` cm), until a steady limit cycle of ``min_cycles`` cycles forms
    (returns it) or ``max_s`` plant seconds pass (raises RelayError). The loop goes back to
    automatic at its old output either way."""
    exp = preset(
        "relay", sp=sp, d=d, hysteresis=hysteresis, max_s=max_s, min_cycles=min_cycles,
        settle_s=settle_s, release=release,
    )  # fmt: skip
    summary = await run_schedule(conn, exp, out_dir)
    if summary.relay is None:  # stopped before it found one
        raise ExperimentError("the relay test was stopped before a limit cycle formed")
    return summary.relay
