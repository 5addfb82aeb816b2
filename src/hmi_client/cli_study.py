"""The baseline sub-commands of ``hmi-client``: step-test, tune simc|relay|best|bo, evaluate,
metrics.

Each prints a readable table, or one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hc900 import LoopTags, Tuning
from hmi_client import data
from hmi_client.analysis.evaluation import episode_metrics
from hmi_client.analysis.fit_figure import fit_figure
from hmi_client.analysis.model_file import ModelFileError, read_models, write_models
from hmi_client.analysis.step_data import steps_from_rows
from hmi_client.clock import level_loop_law
from hmi_client.config import PlcConnection
from hmi_client.errors import ProcedureError, TagError
from hmi_client.experiments import (
    CONDITIONS,
    evaluate,
    find_best,
    find_best_robust,
    relay_test,
    run_step_test,
    search_gains,
    sensitivity_test,
)
from hmi_client.tags import TagClient
from loopmath import sensitivity as sens
from loopmath.fopdt import FitError, StepFit
from loopmath.metrics import average
from loopmath.oracle import starts_from_models
from loopmath.relay import RelayError, relay_tuning
from loopmath.robust import MAX_OS_PCT, reference_pi, robust_starts
from loopmath.sine_test import frequencies as sine_frequencies
from loopmath.tuning_rules import simc_pi

METRIC_KEYS = ("iae", "ise", "tv", "tv_u", "os_pct", "st_s")


def add_parsers(sub: Any, common: argparse.ArgumentParser) -> None:
    st = sub.add_parser(
        "step-test", parents=[common], help="open-loop flow-setpoint steps, fit a FOPDT model"
    )
    st.add_argument("--out", type=Path, required=True, help="data directory")
    st.add_argument("--du", type=float, default=2.0, help="step of loop 1's output, %% (default 2)")
    st.add_argument(
        "--hold-s", type=float, default=1200.0, help="plant seconds per step (default 1200)"
    )
    st.add_argument(
        "--model-out",
        type=Path,
        help="write the model as JSON here (default OUT/model.json), its fit figure beside it (.png)",
    )
    st.add_argument("--json", action="store_true")
    tune = sub.add_parser(
        "tune", parents=[common], help="gains from a rule (simc, relay) or a search (best, bo)"
    )
    tsub = tune.add_subparsers(dest="rule", required=True)
    simc = tsub.add_parser("simc", parents=[common], help="SIMC PI from a FOPDT model")
    simc.add_argument(
        "--tc",
        type=float,
        action="append",
        required=True,
        help="closed-loop time constant, s (repeatable)",
    )
    src = simc.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", help="K,tau,theta")
    src.add_argument("--from", dest="model_file", type=Path, help="model JSON from step-test")
    simc.add_argument("--json", action="store_true")
    relay = tsub.add_parser("relay", parents=[common], help="relay autotuning on the PLC")
    relay.add_argument("--mode", choices=["slow", "fast"], default="slow")
    relay.add_argument(
        "--d", type=float, default=5.0, help="relay amplitude, %% of output (default 5)"
    )
    relay.add_argument("--hysteresis", type=float, default=0.1, help="cm (default 0.1)")
    relay.add_argument("--out", type=Path, required=True, help="data directory")
    relay.add_argument("--json", action="store_true")
    for name, budget, what in (
        (
            "best",
            80,
            "the best PID this loop allows (the oracle): a direct search in log-gains from the "
            "step-test model's optima and SIMC (--from; with neither --from nor --start the "
            "step test runs first), and --start",
        ),
        ("bo", 15, "Bayesian optimisation with the agent's experiment budget (15 evaluations)"),
    ):
        se = tsub.add_parser(name, parents=[common], help=what + ", over the evaluation sequence")
        more = "; 40 with --robust, each four schedules" if name == "best" else ""
        se.add_argument(
            "--budget", type=int, default=None, help=f"evaluations (default {budget}{more})"
        )
        se.add_argument(
            "--max-os", type=float, default=None,
            help="overshoot limit, %% (default 8; --robust has its own: 10 nominal, 20 perturbed)",
        )  # fmt: skip
        if name == "bo":
            se.add_argument("--seed", type=int, default=0, help="the search's seed (default 0)")
        else:
            se.add_argument(
                "--from", dest="model_file", type=Path,
                help="model JSON from step-test: start from its optima and SIMC",
            )  # fmt: skip
            se.add_argument(
                "--robust", action="store_true",
                help="optimise the robust merit: the mean IAE over nominal, outflow valve 50 %% "
                     "and flow Gain halved, with %%OS <= 10/20 and a load step (valve x0.7 and "
                     "back) no worse than the reference SIMC's; needs a model (--from, or the "
                     "step test runs first)",
            )  # fmt: skip
            se.add_argument(
                "--reference-tc", type=float, default=None, metavar="S",
                help="--robust: the reference SIMC's Tc, s (default 20, the paper's)",
            )  # fmt: skip
            se.add_argument(
                "--screen", type=int, default=8, metavar="N",
                help="--robust: tunings spread around the reference, tried first (default 8)",
            )  # fmt: skip
            se.add_argument(
                "--load-hold-s", type=float, default=1200.0, metavar="S",
                help="--robust: plant seconds at each valve opening of the load step "
                     "(default 1200)",
            )  # fmt: skip
        se.add_argument(
            "--hold-s", type=float, default=240.0, help="plant seconds per step (default 240)"
        )
        se.add_argument(
            "--setpoints", metavar="SP,SP,SP,SP",
            help="the evaluation's four setpoints, PV units (default 60,65,60,63: the paper's)",
        )  # fmt: skip
        se.add_argument(
            "--start", action="append", default=[], metavar="KP,KI,KD",
            help="a tuning to try first (repeatable), e.g. SIMC's",
        )  # fmt: skip
        se.add_argument(
            "--apply", action="store_true", help="write the best gains to the loop at the end"
        )
        se.add_argument(
            "--out", type=Path, required=True,
            help="data directory: a trial-NNN run per evaluation, search.csv, best.json",
        )  # fmt: skip
        se.add_argument("--json", action="store_true")
    test = sub.add_parser("test", parents=[common], help="live tests of the loop in force")
    testsub = test.add_subparsers(dest="test", required=True)
    se = testsub.add_parser(
        "sensitivity", parents=[common],
        help="Ms measured on the live loop: a small setpoint sine at 6-10 frequencies around "
             "the crossover, one after the other, and |S(jw)| at each (loop 1 stays in auto)",
    )  # fmt: skip
    se.add_argument(
        "--amp", type=float, default=1.0,
        help="the output sine's amplitude, %% of output (default 1; the setpoint's is sized "
             "for it)",
    )  # fmt: skip
    se.add_argument(
        "--band", type=float, default=None,
        help="stop, and restore the setpoint, if the PV leaves the setpoint by more than this, "
             "PV units (default 3 %% of the PV span)",
    )  # fmt: skip
    wsrc = se.add_mutually_exclusive_group(required=True)
    wsrc.add_argument(
        "--from", dest="model_file", type=Path,
        help="model JSON from step-test: frequencies around its peak of |S| for the tuning in "
             "force, its |S| beside the measured",
    )  # fmt: skip
    wsrc.add_argument("--w", metavar="W,W,...", help="the frequencies, rad/s")
    se.add_argument(
        "--points", type=int, default=8, help="frequencies with --from (default 8; 6-10 "
        "around the crossover)",
    )  # fmt: skip
    se.add_argument("--periods", type=int, default=4, help="periods measured (default 4)")
    se.add_argument(
        "--settle-periods", type=int, default=2, help="periods before measuring (default 2)"
    )
    se.add_argument("--setpoint", type=float, help="PV units (default: the one in force)")
    se.add_argument("--out", type=Path, required=True, help="data directory")
    se.add_argument("--json", action="store_true")
    ev = sub.add_parser(
        "evaluate", parents=[common], help="the paper's evaluation sequence and its metrics"
    )
    ev.add_argument("--gains", help="kp,ki,kd to evaluate (default: the gains in the PLC)")
    ev.add_argument("--condition", choices=list(CONDITIONS), default="nominal")
    ev.add_argument("--out", type=Path, required=True, help="data directory")
    ev.add_argument(
        "--hold-s", type=float, default=240.0, help="plant seconds per step (default 240)"
    )
    ev.add_argument("--json", action="store_true")
    me = sub.add_parser(
        "metrics", parents=[common], help="metrics of the step changes in recorded data"
    )
    me.add_argument("file", type=Path, help="a data directory or one process-*.csv file")
    me.add_argument("--json", action="store_true")


def _numbers(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise TagError(f"{what}: {text!r} is not {n} comma-separated numbers") from None
    if len(vals) != n:
        raise TagError(f"{what}: {text!r} is not {n} comma-separated numbers")
    return vals


def _table(rows: dict[str, dict[str, float]]) -> str:
    head = f"{'':<14}" + "".join(f"{k:>10}" for k in METRIC_KEYS)
    return "\n".join(
        [
            head,
            *(
                f"{name:<14}" + "".join(f"{m[k]:10.2f}" for k in METRIC_KEYS)
                for name, m in rows.items()
            ),
        ]
    )


def _emit(args: argparse.Namespace, result: dict[str, Any], text: str) -> int:
    print(json.dumps(result) if args.json else text)
    return 0


async def step_test(args: argparse.Namespace, conn: PlcConnection) -> int:
    try:
        model, second = await run_step_test(conn, args.out, du=args.du, hold_s=args.hold_s)
    except FitError as exc:
        raise ProcedureError(f"step test: {exc}") from exc
    path = args.model_out or args.out / "model.json"
    doc = write_models(path, model, second)
    this_run = data.data_files(args.out)[-1]  # the newest file: the step test just run
    figure = fit_figure(steps_from_rows(data.read_rows(this_run)), model, path.with_suffix(".png"))
    text = (
        f"FOPDT: K {model.k:.3f}, tau {model.tau:.2f} s, theta {model.theta:.2f} s "
        f"(rms {model.rms:.3f}, R^2 {model.r2:.4f}); with a second lag: K {second.k:.3f}, "
        f"tau {second.tau:.2f} s, tau2 {second.tau2:.2f} s, theta {second.theta:.2f} s "
        f"(rms {second.rms:.3f}); written to {path}, fit figure {figure}"
    )
    return _emit(args, {**doc, "model_file": str(path), "figure": str(figure)}, text)


def _load_model(args: argparse.Namespace) -> StepFit:
    if args.model:
        k, tau, theta = _numbers(args.model, 3, "--model")
        try:
            return StepFit(k=k, tau=tau, theta=theta)
        except ValueError:
            raise TagError(f"--model K,TAU,THETA: tau must be > 0 and theta >= 0, not "
                           f"{tau:g}, {theta:g}") from None
    try:
        return read_models(args.model_file)[0]
    except ModelFileError as exc:
        raise TagError(f"--from {args.model_file}: {exc}") from exc


async def tune(args: argparse.Namespace, conn: PlcConnection) -> int:
    if args.rule == "simc":
        m = _load_model(args)
        try:
            results = [simc_pi(m.k, m.tau, m.theta, tc) for tc in args.tc]
        except ValueError as exc:
            raise TagError(str(exc)) from exc
        out = [
            {
                "tc": r.tc,
                "kc": r.kc,
                "tau_i": r.tau_i,
                **r.gains.pid_dict(),
                **r.hc900.model_dump(),
            }
            for r in results
        ]
        lines = [
            f"{'Tc [s]':>8} {'kp':>8} {'ki [1/s]':>10} {'tau_I [s]':>10} {'Gain':>8} {'Reset':>8}"
        ]
        lines += [
            f"{o['tc']:8.2f} {o['kp']:8.3f} {o['ki']:10.5f} {o['tau_i']:10.2f} {o['gain']:8.3f} {o['reset']:8.4f}"
            for o in out
        ]
        return _emit(
            args,
            {"model": {"K": m.k, "tau": m.tau, "theta": m.theta}, "simc": out},
            "\n".join(lines),
        )
    if args.rule in ("best", "bo"):
        return await tune_search(args, conn)
    try:
        cycle = await relay_test(conn, args.out, d=args.d, hysteresis=args.hysteresis)
    except RelayError as exc:
        raise ProcedureError(f"relay test aborted: {exc}") from exc
    g = relay_tuning(cycle, args.mode)
    hc = TagClient(conn).tuning_for(g)
    result = {
        "ku": cycle.ku,
        "pu_s": cycle.period_s,
        "amplitude": cycle.amplitude,
        "mode": args.mode,
        **g.pid_dict(),
        **hc.model_dump(),
    }
    text = (
        f"limit cycle: Ku {cycle.ku:.3f}, Pu {cycle.period_s:.2f} s; {args.mode} rule: kp {g.kp:.4f}, "
        f"ki {g.ki:.5f} 1/s, kd {g.kd:.4f} s (Gain {hc.gain:.3f}, Reset {hc.reset:.4f}, Rate {hc.rate:.5f})"
    )
    return _emit(args, result, text)


def _gains(text: str, what: str) -> Tuning:
    kp, ki, kd = _numbers(text, 3, what)
    try:
        return Tuning(kp=kp, ki=ki, kd=kd)
    except ValueError as exc:
        raise TagError(f"{what}: {exc}") from None


async def tune_search(args: argparse.Namespace, conn: PlcConnection) -> int:
    robust = getattr(args, "robust", False)
    if robust and args.max_os is not None:
        raise TagError("--max-os: --robust has its own limits (10 % nominal, 20 % perturbed)")
    if args.budget is None:
        args.budget = 40 if robust else 80 if args.rule == "best" else 15
    if args.budget < 1:
        raise TagError("--budget: must be at least 1 evaluation")
    if args.max_os is None:
        args.max_os = 8.0
    if robust:
        if args.screen < 0:
            raise TagError("--screen: must be 0 or more")
        if args.load_hold_s <= 0:
            raise TagError("--load-hold-s: must be more than 0 s")
        if args.reference_tc is not None and args.reference_tc <= 0:
            raise TagError("--reference-tc: must be more than 0 s")
    start = [_gains(g, "--start") for g in args.start]
    sps = _numbers(args.setpoints, 4, "--setpoints") if args.setpoints else None
    if robust:
        return await _tune_robust(args, conn, start, sps)
    trials: list[Any]
    if args.rule == "best":
        starts = await _oracle_starts(args, conn, start)
        oracle = await find_best(
            conn, args.out, starts=starts, budget=args.budget, max_os=args.max_os,
            hold_s=args.hold_s, setpoints=sps,
        )  # fmt: skip
        best: Any = oracle.best
        trials = oracle.trials
        extra: dict[str, Any] = {"starts": [g.pid_dict() for g in starts]}
    else:
        gs = await search_gains(
            conn, args.out, budget=args.budget, max_os=args.max_os, seed=args.seed,
            hold_s=args.hold_s, start=start, setpoints=sps,
        )  # fmt: skip
        best, trials, extra = gs.best, gs.trials, {"seed": args.seed}
    result = {
        "method": args.rule, "budget": args.budget, "max_os": args.max_os, **extra,
        "best": best.as_dict(), "history": str(args.out / "search.csv"),
    }  # fmt: skip
    applied = "; " + w if (w := await _save_best(args, conn, result, best.gains)) else ""
    g = best.gains
    text = (
        f"{args.rule}: best of {len(trials)} evaluations (trial {best.number}): kp {g.kp:.4f}, "
        f"ki {g.ki:.5f} 1/s, kd {g.kd:.4f} s: IAE {best.iae:.2f}, %OS {best.os_pct:.2f}"
        f"{'' if best.feasible else f' (no trial met %OS <= {args.max_os:g})'}; "
        f"history in {args.out / 'search.csv'}{applied}"
    )
    return _emit(args, result, text)


async def _save_best(
    args: argparse.Namespace, conn: PlcConnection, result: dict[str, Any], gains: Tuning
) -> str:
    """OUT/best.json; with --apply, ``gains`` written to the loop: what was written, or ''."""
    (args.out / "best.json").write_text(json.dumps(result, indent=2), encoding="utf-8")
    if not args.apply:
        return ""
    async with TagClient(conn) as plc:
        hc = await plc.write_tuning(gains)
    return f"written to the loop (Gain {hc.gain:.3f}, Reset {hc.reset:.4f}, Rate {hc.rate:.5f})"


async def _tune_robust(
    args: argparse.Namespace, conn: PlcConnection, start: list[Tuning], sps: list[float] | None
) -> int:
    """``tune best --robust``: the robust oracle from the model's robust starts and --start."""
    fopdt, sopdt, rest = await _model_and_loop(args, conn)
    try:
        reference = reference_pi(fopdt, tc_s=args.reference_tc)
        starts = robust_starts(fopdt, sopdt, reference, out_pct=rest,
                               screen=args.screen) + start  # fmt: skip
    except ValueError as exc:
        raise TagError(f"--from {args.model_file}: {exc}") from exc
    found = await find_best_robust(
        conn, args.out, reference=reference, starts=starts, budget=args.budget,
        hold_s=args.hold_s, load_hold_s=args.load_hold_s, setpoints=sps,
    )  # fmt: skip
    best = found.oracle.best
    score = found.scores[best.number]
    result = {
        "method": "best", "robust": True, "budget": args.budget,
        "max_os": dict(MAX_OS_PCT), "reference": reference.model_dump(),
        "load_limit": found.load_limit, "iae_limits": found.iae_limits,
        "starts": [g.pid_dict() for g in starts],
        "best": best.as_dict(), "score": score.as_dict(),
        "history": str(args.out / "search.csv"),
    }  # fmt: skip
    applied = "\n" + w if (w := await _save_best(args, conn, result, best.gains)) else ""
    g, r = best.gains, reference
    per = ", ".join(
        f"{c} {score.outcomes[c].iae:.2f} ({score.outcomes[c].os_pct:.1f} %OS)"
        for c in CONDITIONS
    )
    caps = ", ".join(f"{c} {v:.2f}" for c, v in found.iae_limits.items())
    text = (
        f"best --robust: best of {len(found.oracle.trials)} evaluations (trial {best.number}): "
        f"kp {g.kp:.4f}, ki {g.ki:.5f} 1/s, kd {g.kd:.4f} s: robust merit {score.merit:.2f}"
        f"{'' if score.feasible else f' (no trial met the constraints; excess {score.excess:.2f})'}"
        f"\n  IAE (%OS): {per}\n  load step IAE {score.load_iae:.1f} against the reference "
        f"SIMC's {found.load_limit:.1f} (kp {r.kp:.4f}, ki {r.ki:.5f} 1/s); its IAE caps "
        f"each condition's: {caps}"
        f"\nhistory in {args.out / 'search.csv'}{applied}"
    )
    return _emit(args, result, text)


async def _model_and_loop(
    args: argparse.Namespace, conn: PlcConnection
) -> tuple[StepFit, StepFit | None, float]:
    """The step-test models (--from, else the step test runs first: its model in
    OUT/step-test/model.json), K in the units of the loop's PV range, and the loop's output at
    rest."""
    if args.model_file is None:
        where = args.out / "step-test"
        print(f"tune best: no --from model: running the step test first ({where})",
              file=sys.stderr)  # fmt: skip
        try:
            tested = await run_step_test(conn, where)
        except FitError as exc:
            raise ProcedureError(f"step test: {exc}") from exc
        args.model_file = where / "model.json"
        write_models(args.model_file, tested.fopdt, tested.sopdt)
    async with TagClient(conn) as plc:
        lo, hi = plc.map.pv_span("loop1")
        unit = plc.map.pv_unit("loop1")
        rest = (await plc.read("loop1.out"))["loop1.out"]  # the output's room to move
    try:
        fopdt, sopdt = read_models(args.model_file, pv_span=hi - lo, units=unit)
    except ModelFileError as exc:
        raise TagError(f"--from {args.model_file}: {exc}") from exc
    return fopdt, sopdt, rest


async def _oracle_starts(
    args: argparse.Namespace, conn: PlcConnection, start: list[Tuning]
) -> list[Tuning]:
    """The model's optima and SIMC (with --from), then --start. With neither, the step test
    runs first (its model in OUT/step-test/model.json): from the gains in force alone the
    search stops at the nearest optimum (1.19 times the best on the paper's rig)."""
    if args.model_file is None and start:
        return start
    fopdt, sopdt, rest = await _model_and_loop(args, conn)
    try:
        models = starts_from_models(fopdt, sopdt, max_os=args.max_os, out_pct=rest)
    except ValueError as exc:
        raise TagError(f"--from {args.model_file}: {exc}") from exc
    return models + start


def _model_s(
    models: tuple[StepFit, StepFit | None], g: Tuning, ws: np.ndarray, *, tf: float, dt: float
) -> np.ndarray:
    """|S(jw)| at ``ws`` for ``g`` on the step test's second-lag model (else its FOPDT one)."""
    m = models[1] or models[0]
    ell = sens.loop_response(ws, kp=g.kp, ki=g.ki, kd=g.kd, tf=tf, dt=dt, **m.plant_kwargs())
    out: np.ndarray = np.abs(1.0 / (1.0 + ell))
    return out


async def test(args: argparse.Namespace, conn: PlcConnection) -> int:
    """``hmi-client test sensitivity``."""
    if not 0 < args.amp <= 10:
        raise TagError(f"--amp: the output's amplitude, in (0, 10] %, not {args.amp:g}")
    if args.band is not None and not args.band > 0:
        raise TagError(f"--band: must be more than 0, not {args.band:g}")
    if not 2 <= args.points <= 20:
        raise TagError(f"--points: 2 to 20 frequencies, not {args.points}")
    if args.periods < 2 or args.settle_periods < 1:
        raise TagError("--periods: at least 2; --settle-periods: at least 1")
    models: tuple[StepFit, StepFit | None] | None = None
    async with TagClient(conn) as plc:
        tags = LoopTags.named("loop1")
        g = await plc.read_tuning(loop=tags.n)
        dt, _, tf = await level_loop_law(plc)
        lo, hi = plc.map.pv_span("loop1")
        unit = plc.map.pv_unit("loop1")
    span = hi - lo
    if args.model_file is not None:
        try:
            models = read_models(args.model_file, pv_span=span, units=unit)
        except ModelFileError as exc:
            raise TagError(f"--from {args.model_file}: {exc}") from exc
        ws = sens.frequencies(dt)
        w_peak = float(ws[int(np.argmax(_model_s(models, g, ws, tf=tf, dt=dt)))])
        freqs = sine_frequencies(w_peak, args.points, dt)
    else:
        freqs = _numbers(args.w, len(args.w.split(",")), "--w")
        if any(not w > 0 or w >= math.pi / dt for w in freqs):
            raise TagError(f"--w: each frequency in (0, {math.pi / dt:.3g}) rad/s (Nyquist)")
    band = 0.03 * span if args.band is None else args.band
    r = await sensitivity_test(
        conn, args.out, freqs=freqs, amp_out=args.amp, band=band, setpoint=args.setpoint,
        settle_periods=args.settle_periods, periods=args.periods,
    )  # fmt: skip
    model_s: list[float | None] = [None] * len(r.points)
    if models is not None:
        at = np.array([pt.w for pt in r.points])
        model_s = [float(x) for x in _model_s(models, g, at, tf=tf, dt=dt)]
    top = r.ms
    result = {
        "gains": r.gains.pid_dict(), "dt": r.dt, "tf": r.tf, "setpoint": r.setpoint,
        "amp_out": args.amp, "band": band, "data_file": str(r.data_file),
        "points": [{**pt.as_dict(), "model_s_abs": ms} for pt, ms in zip(r.points, model_s,
                                                                         strict=True)],
        "ms": abs(top.s), "ms_se": top.s_abs_se, "ms_w": top.w,
    }  # fmt: skip
    lines = [f"{'w rad/s':>9} {'|S|':>7} {'+-':>6} {'phase':>7} {'out amp %':>9}"
             + ("  model |S|" if models is not None else "")]  # fmt: skip
    for pt, ms in zip(r.points, model_s, strict=True):
        d = pt.as_dict()
        lines.append(f"{pt.w:9.4f} {d['s_abs']:7.3f} {pt.s_abs_se:6.3f} {d['s_phase_deg']:7.1f} "
                     f"{pt.out_amp:9.3f}" + ("" if ms is None else f"  {ms:9.3f}"))  # fmt: skip
    g = r.gains
    lines.append(f"Ms {abs(top.s):.3f} +- {top.s_abs_se:.3f} at {top.w:.4f} rad/s (the largest "
                 f"of {len(r.points)} frequencies), kp {g.kp:.4f}, ki {g.ki:.5f} 1/s, kd "
                 f"{g.kd:.4f} s; data in {r.data_file}")  # fmt: skip
    return _emit(args, result, "\n".join(lines))


async def run_evaluate(args: argparse.Namespace, conn: PlcConnection) -> int:
    gains = _gains(args.gains, "--gains") if args.gains else None
    r = await evaluate(conn, gains, args.out, condition=args.condition, hold_s=args.hold_s)
    rows = {f"step {ep}": m.model_dump() for ep, m in r.steps.items()}
    rows["average"] = r.average.as_dict()
    result = r.model_dump(mode="json")
    return _emit(args, result, f"evaluation ({args.condition})\n" + _table(rows))


def _rows_of(path: Path) -> list[data.Row]:
    if not path.exists():
        raise TagError(f"{path}: no such file or directory")
    return data.read_rows(path)


async def metrics(args: argparse.Namespace, conn: PlcConnection) -> int:
    per = episode_metrics(_rows_of(args.file))
    if not per:
        raise TagError(f"{args.file}: no step changes in the data")
    avg = average(list(per.values()))
    result = {"steps": {ep: m.as_dict() for ep, m in per.items()}, "average": avg}
    table = {f"episode {ep}": m.as_dict() for ep, m in per.items()} | {"average": avg}
    return _emit(args, result, _table(table))
