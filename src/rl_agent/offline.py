"""Tuning from the historian: a proposal from recorded plant data alone, nothing written.

``rl-agent offline --data DIR --out proposal.json`` reads a plant's history
(:mod:`hmi_client.historian`: the HMI's own recordings, a historian's CSV export, or a Minari
dataset), screens it, identifies the loop's model from the same closed-loop data
(:mod:`loopmath.identify`) and proposes a tuning by one of three methods:

- ``model`` (the default): the models' robust best (:func:`robust_search`: the least robust
  merit, ``loopmath.robust``, the mean evaluation IAE under nominal, valve at 50 % and flow
  Gain halved as ``loopmath.robust.MODEL_CONDITIONS`` change a model, with the overshoot
  limits, a load step and each condition no worse than SIMC Tc = 20's, over the identified
  model, its bootstrap replicates and their dead-time twins, :func:`robust_models`), at Ms
  ``ROBUST_TARGET_MS`` first, then the more cautious; with ``objective`` "nominal", the
  model's best on the nominal evaluation alone (:func:`model_search`, at Ms ``TARGET_MS``);
- ``context``: the pretrained context agent (:mod:`rl_agent.meta`) reading the history's
  setpoint moves as its context, one move at a time; the proposal is the median of its
  answers in log-gains, their spread its uncertainty;
- ``simc``: the classical peer, SIMC PI (Tc = theta) on the identified model's half-rule
  FOPDT: a step test's rule, from data that held no step test.

Whatever the method, the proposal passes the rules an online write passes
(:func:`rl_agent.safety.safe_tuning`: the bounds, the controller's Reset range, and Ms on the
identified model; not the per-episode step, as this is one change an operator confirms),
unchanged: a candidate the rules would change is not proposed, and the reason is recorded. And
it must be predicted better than the tuning in force, by ``MIN_GAIN_PCT``, on the identified
model and on every bootstrap replicate of it (with the robust objective: its robust score,
the merit plus ``loopmath.oracle.OS_PENALTY`` per % over the constraints, so that a tuning in
force that rejects a load worse than SIMC is beaten by one that does not); if none is, no
proposal is made, and the document says why.

The anti-windup gain ``ktau`` is kept as it is in force (the evaluation it is judged on does
not reach the output's limits on a tuning the Ms check passes; None where the data do not
carry it). The document (``proposal.json``, ``hmi_client.proposal``) says the tuning in force,
the proposed one, each one's predicted robust score on the identified model, the predicted
change in the objective (the robust merit, or the evaluation's IAE) with its spread over the
models, the model and the
proposal's Ms on it, and how much of the data was used and why the rest was not.
``hmi-client write --from proposal.json`` applies it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hc900 import Tuning
from hmi_client.historian import History, HistoryRefused, Screened, check_excitation, screen
from hmi_client.proposal import FORMAT, VERSION
from loopmath import identify, robust
from loopmath.identify import Fit, IdentificationError, model_doc
from loopmath.model import LoopModel
from loopmath.oracle import Oracle, model_starts, penalised
from loopmath.tuning_rules import simc_pi
from rl_agent import context
from rl_agent.config import WIDE_BOUNDS, AgentConfig
from rl_agent.safety import ms, safe_tuning

Method = Literal["model", "context", "simc"]
METHODS: tuple[Method, ...] = ("model", "context", "simc")
TARGET_MS = (1.8, 1.6)  # the model search's Ms limits, in order (bench.offline)
MAX_MS = 2.0  # the Ms limit a proposal is checked against on the identified model
# % overshoot the model search may predict: the model, without the rig's fast lags, predicts
# 1 to 7 points less than the rig shows (bench.offline), and the best PIDs' limit is 8 on the rig
MODEL_MAX_OS = 5.0
SEARCH_BUDGET = 100  # model evaluations of the search (0.3 s)
# The robust search's (each evaluation is 18 models' robust scores): at 100 its best on the
# held-out tanks' records still moved with the last digits of the load reference (held-out 11:
# 1.38 or 1.51 times the robust best); at 300, 1.17, and 1.05 in median (bench.robust).
ROBUST_BUDGET = 300
MS_PENALTY = 200.0  # IAE per unit of Ms over the limit, in the search's merit
# A proposal must be predicted this much better (%) than the tuning in force on every model
# (the nominal and each bootstrap one): the bootstrap's spread is the data's, while the model's
# structure errs by more (predicted gains 2-12 points above the rig's, bench.offline)
MIN_GAIN_PCT = 5.0
MIN_R2 = 0.9  # below this the output does not explain the PV: not a closed level loop
BOOTSTRAP = 8
TF = 0.1  # the level loop's derivative filter (the soft-PLC's default)


class ProposalError(ValueError):
    """The history cannot give a proposal (refused data, an unknown tuning in force)."""


@dataclass(frozen=True)
class Candidate:
    method: str
    gains: Tuning
    note: str


def in_force_of(h: History, scr: Screened) -> Tuning:
    """The tuning in force at the end of the record (the last sample's gains)."""
    pid = float(h.kp[-1]), float(h.ki[-1]), float(h.kd[-1])
    if not all(math.isfinite(x) for x in pid):
        raise ProposalError("the tuning in force is unknown (the data carry no gains): give "
                            "--in-force KP,KI,KD")  # fmt: skip
    return Tuning(kp=pid[0], ki=pid[1], kd=pid[2])


LEAD_S = 1200.0  # a move's window starts at most this long before it
AFTER_PREVIOUS_S = 300.0  # and no sooner than this after the move before it
MOVE_WINDOW_S = 2400.0  # and runs at most this long after it (or to the next move)
MIN_WINDOW_S = 300.0


def move_windows(h: History, scr: Screened) -> list[tuple[int, int]]:
    """The stretches the model is identified from: each setpoint move in a usable segment,
    with what came before it back to ``AFTER_PREVIOUS_S`` after the move before (at most
    ``LEAD_S``), and after it to the next move (at most ``MOVE_WINDOW_S``). There the output
    moves because the setpoint did, which is known; elsewhere it moves against loads, which are
    not, and which a fit would take for the plant (the closed loop's classic bias). The stretch
    before the move is what pins the gain down: each window's free response (its state at the
    start, :mod:`loopmath.identify`) could otherwise take up a step response that began with
    the window."""
    out = []
    lead, after, most, least = (round(x / h.dt_s) for x in (LEAD_S, AFTER_PREVIOUS_S,
                                                            MOVE_WINDOW_S, MIN_WINDOW_S))  # fmt: skip
    for s in scr.segments:
        sp = h.sp[s.start : s.stop]
        moves = (np.flatnonzero(np.abs(np.diff(sp)) >= 0.005 * h.width) + 1 + s.start).tolist()
        if not moves:
            continue
        prev = [s.start - after, *moves[:-1]]
        for p_, i, nxt in zip(prev, moves, [*moves[1:], s.stop], strict=True):
            a = max(s.start, i - lead, min(p_ + after, i - 1))
            b = min(nxt, i + most, s.stop)
            if b - a >= least:
                out.append((a, b))
    return out


def identify_loop(h: History, scr: Screened, *, bootstrap: int, seed: int) -> Fit:
    """The model from the setpoint moves in the screened segments (:func:`move_windows`), or,
    without any, from all of them; refused (HistoryRefused) when the output does not explain
    the PV, which is not then a closed level loop."""
    spans = move_windows(h, scr)
    if len(spans) >= 2:
        u, y = h.out, h.pct(h.pv)
        wins = [(u[a:b], y[a:b]) for a, b in spans]
    else:
        wins = identify.windows(h.out, h.pct(h.pv), [(s.start, s.stop) for s in scr.segments],
                                dt=h.dt_s)  # fmt: skip
    try:
        fit = identify.fit(wins, dt=h.dt_s, bootstrap=bootstrap, seed=seed)
    except IdentificationError as e:
        raise HistoryRefused([f"no model can be identified: {e}"]) from e
    if fit.r2 < MIN_R2:
        raise HistoryRefused([
            f"not a closed level loop: the output does not explain the PV (the model's R2 "
            f"{fit.r2:.2f} over {fit.windows} windows, below {MIN_R2:g})"])  # fmt: skip
    return fit


def operating_out(h: History, scr: Screened) -> float:
    """The output where the loop runs (the median over the last usable segment), %."""
    last = scr.segments[-1]
    return float(np.median(h.out[last.start : last.stop]))


def model_search(m: LoopModel, out_pct: float, *, max_ms: float, max_os: float = MODEL_MAX_OS,
                 budget: int = SEARCH_BUDGET) -> Tuning:  # fmt: skip
    """The tuning with the least evaluation IAE the model predicts
    (:func:`loopmath.identify.predicted_evaluation`), with its predicted % OS at most
    ``max_os`` and its Ms on the model at most ``max_ms``: the oracle's compass search
    (:class:`loopmath.oracle.Oracle`) run against the model, from the model's own optima and
    SIMC. (Nelder-Mead alone, ``model_optimum``, went wrong on three of eighteen identified
    models, 1.27-1.48 times the best PID: bench.offline, docs/design-notes.md.)"""
    room = max(min(out_pct, 100.0 - out_pct), 1.0)
    starts = model_starts(k=m.k, tau=m.tau, theta=m.theta, tau2=m.tau2, max_os=max_os,
                          u_range=room * 100.0 / 5.0)  # fmt: skip
    starts += [c.gains for c in simc_candidates(m)]
    o = Oracle(budget=budget, max_os=max_os, starts=starts)
    while not o.done:
        g = o.ask()
        iae, os_ = identify.predicted_evaluation(g.kp, g.ki, g.kd, m, out_pct=out_pct)
        v = ms(g, m, dt=1.0, tf=TF)
        if v > max_ms:  # infeasible, and the merit still says which way is back
            iae, os_ = iae + MS_PENALTY * (v - max_ms), max(os_, 1e3)
        o.tell(g, iae, os_)
    return o.best.gains


ROBUST_SCREEN = 16  # the robust search's spread starts around the reference
# The robust search's Ms limits on the identified model, in order. An identified model's dead
# time stands in for lags, and overstates Ms where derivative action works: the held-out tanks'
# robust bests have Ms 1.6-3.8 on their identified models. With 1.6 first the proposal was
# 1.17 times the robust best in median, 1.38 at worst (bench.robust, 20 held-out tanks); from
# MAX_MS, the check's own limit, 1.07 in median (docs/design-notes.md).
ROBUST_TARGET_MS = (2.0, 1.6, 1.4)


def robust_models(fit: Fit) -> list[LoopModel]:
    """The models the robust objective is taken over: the identified one and its bootstrap
    replicates, each with a twin whose dead time has taken half of its second lag (Skogestad's
    half rule). Closed-loop data tell the dead time from a short second lag poorly: on the
    paper's rig they identified 2.8 s where the step test fits 4.7 s, and a search on that
    model alone chose derivative action whose overshoot on the rig was 8-15 points above the
    model's."""
    base = [fit.model, *fit.boot]
    return base + [m.model_copy(update={"theta": m.theta + m.tau2 / 2.0}) for m in base]


# Each condition's IAE capped at the reference's on every model too ("no tuning any tuner
# writes is worse than SIMC Tc = 20 under any single condition"). On the 20 held-out tanks
# (bench.robust): none of the proposals is worse than SIMC Tc = 20 anywhere (3 were, with the
# valve at 50 %), at 1.093 times the robust best in median (1.050), 1.481 at worst (1.349), 5
# over a constraint (3).
CAP_CONDITIONS = True

Limits = tuple[float, dict[str, float] | None]


@functools.lru_cache(maxsize=256)
def _model_caps(m: LoopModel, out_pct: float) -> tuple[float, tuple[tuple[str, float], ...]]:
    """``loopmath.robust.model_caps``, once per model: a proposal asks for the same 18 models'
    limits five times (its three searches and its predictions), a step fit and four
    simulations each."""
    load, caps = robust.model_caps(m, out_pct)
    return load, tuple(caps.items())


def robust_limits(models: list[LoopModel], out_pct: float) -> list[Limits]:
    """Each model's limits: its reference tuning's load IAE (``loopmath.robust.model_caps``:
    SIMC PI, Tc = 20 s, on the FOPDT a step test on the model fits) and, with
    ``CAP_CONDITIONS``, the reference's IAE under each condition."""
    out: list[Limits] = []
    for m in models:
        load, caps = _model_caps(m, out_pct)
        out.append((load, dict(caps) if CAP_CONDITIONS else None))
    return out


def robust_scores(
    g: Tuning, models: list[LoopModel], out_pct: float, dt: float = 1.0
) -> list[robust.RobustScore]:
    """The robust score (``loopmath.robust.model_score``) of ``g`` on each model, each against
    its own reference's limits (:func:`robust_limits`)."""
    return [robust.model_score(g, m, out_pct, load, dt=dt, iae_limits=caps)
            for m, (load, caps) in zip(models, robust_limits(models, out_pct), strict=True)]  # fmt: skip


def robust_search(fit: Fit, out_pct: float, *, max_ms: float,
                  budget: int = ROBUST_BUDGET) -> Tuning:  # fmt: skip
    """The tuning with the least robust merit the models predict: the mean, over
    :func:`robust_models`, of the evaluation IAE under the paper's three conditions
    (``loopmath.robust.MODEL_CONDITIONS``), under the overshoot limits (less
    ``MODEL_OS_MARGIN``) and a load step and each condition's IAE no worse than the
    reference's on every model (``CAP_CONDITIONS``), and
    with Ms at most ``max_ms`` on the identified model. The oracle's compass search from the
    robust starts (AMIGO, the reference, the model's optima, tunings spread around the
    reference)."""
    m = fit.model
    models = robust_models(fit)
    ref = robust.model_reference(m)
    room = max(min(out_pct, 100.0 - out_pct), 1.0)
    starts = robust.robust_starts(robust.half_rule(m), None, ref, out_pct=out_pct,
                                  screen=ROBUST_SCREEN)  # fmt: skip
    starts += model_starts(k=m.k, tau=m.tau, theta=m.theta, tau2=m.tau2, max_os=MODEL_MAX_OS,
                           u_range=room * 100.0 / 5.0)  # fmt: skip
    o = Oracle(budget=budget, max_os=robust.MAX_OS_PCT["nominal"], starts=starts)
    while not o.done:
        g = o.ask()
        scores = robust_scores(g, models, out_pct)
        merit = float(np.mean([sc.merit for sc in scores]))
        excess = max(sc.excess for sc in scores)
        v = ms(g, m, dt=1.0, tf=TF)
        if v > max_ms:  # infeasible, and the merit still says which way is back
            excess += MS_PENALTY * (v - max_ms)
        o.tell(g, merit, max(sc.worst_os_pct for sc in scores), excess=excess)
    return o.best.gains


Objective = Literal["robust", "nominal"]
OBJECTIVES: tuple[Objective, ...] = ("robust", "nominal")


def _model_candidates(fit: Fit, out_pct: float, objective: Objective) -> list[Candidate]:
    out = []
    for ms_ in ROBUST_TARGET_MS if objective == "robust" else TARGET_MS:
        if objective == "robust":
            g = robust_search(fit, out_pct, max_ms=ms_)
            note = (f"the models' robust best at Ms <= {ms_:g} (the mean IAE over nominal, "
                    "valve 50 % and flow Gain halved; the load step and each of them no worse "
                    "than SIMC's)")  # fmt: skip
        else:
            g = model_search(fit.model, out_pct, max_ms=ms_)
            note = f"the model's best at Ms <= {ms_:g}, % OS <= {MODEL_MAX_OS:g}"
        out.append(Candidate("model", g, note))
    return out


def simc_candidates(m: LoopModel) -> list[Candidate]:
    """SIMC PI on the half-rule FOPDT of the identified model: Tc = theta (Skogestad's tight
    control), then Tc = 2 theta."""
    theta = m.theta + m.tau2 / 2.0
    tau = m.tau + m.tau2 / 2.0
    out = []
    for tc in (max(theta, 1.0), max(2.0 * theta, 2.0)):
        r = simc_pi(m.k, tau, theta, tc)
        out.append(Candidate("simc", r.gains,
                             f"SIMC PI, Tc = {tc:.3g} s, on K {m.k:.3g}, tau {tau:.4g} s, "
                             f"theta {theta:.3g} s (half rule)"))  # fmt: skip
    return out


def move_contexts(h: History, scr: Screened) -> list[np.ndarray]:
    """The context (``rl_agent.context``) of every setpoint move in the usable segments that
    is followed by ``context.HOLD`` samples at that setpoint."""
    out = []
    width = h.width
    for s in scr.segments:
        sp = h.sp[s.start : s.stop]
        moves = np.flatnonzero(np.abs(np.diff(sp)) >= 0.005 * width) + 1
        for j in moves:
            i = s.start + int(j)
            if i + context.HOLD > s.stop or np.any(np.abs(np.diff(h.sp[i : i + context.HOLD])) > 0):
                continue
            g = Tuning(kp=float(h.kp[i]), ki=float(h.ki[i]), kd=float(h.kd[i]))
            out.append(context.of_samples(
                h.pv[i : i + context.HOLD] - h.span[0], h.out[i : i + context.HOLD],
                sp=float(h.sp[i]) - h.span[0], sp_before=float(h.sp[i - 1]) - h.span[0],
                out_before=float(h.out[i - 1]), gains=g, span=width))  # fmt: skip
    return out


def context_candidate(h: History, scr: Screened, tuner_path: Path | None) -> tuple[Candidate, dict[str, Any]]:
    """The pretrained agent's answer to each setpoint move, one move a context; their median
    in log-gains, and their spread (10th-90th percentile)."""
    from rl_agent import meta

    ctxs = move_contexts(h, scr)
    if not ctxs:
        raise ProposalError(f"the context method needs setpoint moves held {context.HOLD} s; "
                            "the usable data hold none")  # fmt: skip
    tuner, _card = meta.load(tuner_path)
    logs = np.array([context.log_gains(tuner.propose([c])) for c in ctxs])
    med = np.median(logs, axis=0)
    g = context.from_log([float(v) for v in med])
    lo, hi = np.percentile(logs, [10, 90], axis=0)
    glo, ghi = context.from_log([float(v) for v in lo]), context.from_log([float(v) for v in hi])
    spread = {k: [getattr(glo, k), getattr(ghi, k)] for k in ("kp", "ki", "kd")}
    return Candidate("context", g,
                     f"median of the pretrained agent's answers to {len(ctxs)} moves"), {
        "moves_read": len(ctxs), "spread": spread}  # fmt: skip


def _judge(c: Candidate, in_force: Tuning, cfg: AgentConfig, dt: float) -> str | None:
    """Why the safety rules would not let ``c`` through unchanged (None: they do)."""
    v = safe_tuning(c.gains, in_force, cfg, dt=dt, tf=TF, factor=math.inf)
    if v.refused == 0 and not v.clipped:
        return None
    b = cfg.bounds
    g = c.gains
    if not (b.kp[0] <= g.kp <= b.kp[1] and b.ki[0] <= g.ki <= b.ki[1] and b.kd[0] <= g.kd <= b.kd[1]):
        return (f"{c.note}: kp {g.kp:.4g}, ki {g.ki:.4g}, kd {g.kd:.4g} outside the bounds "
                f"(kp {b.kp}, ki {b.ki}, kd {b.kd})")  # fmt: skip
    if v.clipped:
        return f"{c.note}: a Reset (ki / kp) the controller does not hold"
    m = ms(c.gains, cfg.model, dt=dt, tf=TF)
    return f"{c.note}: Ms {m:.2f} on the identified model, above {cfg.max_ms:g}"


def offline_config(cfg: AgentConfig, m: LoopModel) -> AgentConfig:
    """The rules a proposal is held to: ``cfg``'s, with the identified model for the Ms check,
    its Ms limit ``MAX_MS`` and the wide bounds unless set."""
    update: dict[str, Any] = {"model": m}
    if "max_ms" not in cfg.model_fields_set:
        update["max_ms"] = MAX_MS
    if "bounds" not in cfg.model_fields_set:
        update["bounds"] = WIDE_BOUNDS
    return cfg.model_copy(update=update)


def _iae_all(g: Tuning, fit: Fit, out_pct: float, dt: float) -> list[float]:
    return [identify.predicted_iae(*g.pid, m, out_pct=out_pct, dt=dt) for m in [fit.model, *fit.boot]]


@dataclass(frozen=True)
class Predicted:
    """What a tuning is predicted to do on each model its objective is taken over (the
    identified one first): ``score``, what candidates are compared on (the nominal
    evaluation's IAE, or the robust score: the merit plus ``OS_PENALTY`` per % over the
    constraints, so that a tuning that rejects the load worse than the reference pays for it);
    ``merit``, what the reported change is of (the IAE, or the robust merit); and ``robust``,
    its robust score on the identified model."""

    score: list[float]
    merit: list[float]
    robust: robust.RobustScore

    @property
    def iae(self) -> float:
        """The nominal evaluation's IAE on the identified model."""
        return self.robust.outcomes["nominal"].iae


def _predict(g: Tuning, fit: Fit, out_pct: float, dt: float, objective: Objective) -> Predicted:
    if objective == "nominal":
        iaes = _iae_all(g, fit, out_pct, dt)
        return Predicted(iaes, iaes, robust_scores(g, [fit.model], out_pct, dt)[0])
    scores = robust_scores(g, robust_models(fit), out_pct, dt)
    return Predicted([penalised(sc.merit, sc.excess) for sc in scores],
                     [sc.merit for sc in scores], scores[0])  # fmt: skip


def propose(
    h: History,
    *,
    method: Method = "model",
    cfg: AgentConfig | None = None,
    in_force: Tuning | None = None,
    bootstrap: int = BOOTSTRAP,
    seed: int = 0,
    tuner_path: Path | None = None,
    objective: Objective = "robust",
) -> dict[str, Any]:
    """The proposal document for history ``h`` (see the module docstring). HistoryRefused for
    data with too little in them; ProposalError for a history it cannot read a tuning from.
    ``objective``: what a candidate is searched for (method "model") and judged on against
    the tuning in force: the robust score (default) or the nominal evaluation's IAE."""
    if method not in METHODS:
        raise ProposalError(f"method {method!r}: one of {', '.join(METHODS)}")
    if objective not in OBJECTIVES:
        raise ProposalError(f"objective {objective!r}: one of {', '.join(OBJECTIVES)}")
    scr = screen(h)
    check_excitation(scr)
    now = in_force if in_force is not None else in_force_of(h, scr)
    fit = identify_loop(h, scr, bootstrap=bootstrap, seed=seed)
    out_pct = operating_out(h, scr)
    rules = offline_config(cfg or AgentConfig(), fit.model)
    extra: dict[str, Any] = {}
    if method == "model":
        cands = _model_candidates(fit, out_pct, objective)
    elif method == "simc":
        cands = simc_candidates(fit.model)
    else:
        c, extra = context_candidate(h, scr, tuner_path)
        cands = [c]
    base = _predict(now, fit, out_pct, h.dt_s, objective)
    finite = h.ktau[np.isfinite(h.ktau)]
    ktau = float(finite[-1]) if len(finite) else None  # the anti-windup gain: kept as it is
    refused: list[str] = []
    chosen: tuple[Candidate, Predicted] | None = None
    for c in cands:
        why = _judge(c, now, rules, h.dt_s)
        if why is not None:
            refused.append(why)
            continue
        pred = _predict(c.gains, fit, out_pct, h.dt_s, objective)
        change = [(p - b) / b for p, b in zip(pred.score, base.score, strict=True)]
        if 100.0 * max(change) > -MIN_GAIN_PCT:
            refused.append(f"{c.note}: not predicted better than the tuning in force by "
                           f"{MIN_GAIN_PCT:g} % on every model (change {100 * change[0]:+.1f} %, "
                           f"worst {100 * max(change):+.1f} %)")  # fmt: skip
            continue
        chosen = (c, pred)
        break

    doc: dict[str, Any] = {
        "format": FORMAT, "version": VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "method": method,
        "data": scr.report(),
        "model": {**model_doc(fit.model), "r2": round(fit.r2, 6), "rms_pct": fit.rms_pct,
                  "windows_used": fit.windows, "windows_left_out": fit.dropped,
                  "left_out_why": "residual far above the others' (a load change, or something "
                                  "else the output does not explain)" if fit.dropped else None,
                  "bootstrap": len(fit.boot), "spread_p10_p90": fit.spread(),
                  "operating_out_pct": out_pct},
        "objective": objective,
        "in_force": {"kp": now.kp, "ki": now.ki, "kd": now.kd, "ktau": ktau,
                     "ms": ms(now, rules.model, dt=h.dt_s, tf=TF),
                     "predicted_iae_s": base.iae, "predicted_score": base.score[0],
                     "predicted_robust": base.robust.as_dict()},
        "rules": {"max_ms": rules.max_ms, "bounds": rules.bounds.model_dump(mode="json"),
                  "dt_s": h.dt_s, "tf": TF},
        "candidates_refused": refused,
        **({"context": extra} if extra else {}),
    }  # fmt: skip
    if chosen is None:
        doc.update(proposed=None, predicted_change_pct=None,
                   reason="no candidate passes the rules and is predicted better than the tuning "
                          "in force: " + "; ".join(refused))  # fmt: skip
        return doc
    c, pred = chosen
    # the change reported is the merit's (the robust score's penalty aside)
    pct = np.array([100.0 * (p - b) / b for p, b in zip(pred.merit, base.merit, strict=True)])
    doc.update(
        proposed={"kp": c.gains.kp, "ki": c.gains.ki, "kd": c.gains.kd, "ktau": ktau,
                  "ms": ms(c.gains, rules.model, dt=h.dt_s, tf=TF),
                  "ms_bootstrap_max": max(ms(c.gains, m, dt=h.dt_s, tf=TF)
                                          for m in [fit.model, *fit.boot]),
                  "predicted_iae_s": pred.iae, "predicted_score": pred.score[0],
                  "predicted_robust": pred.robust.as_dict(),
                  "how": c.note},
        predicted_change_pct={"nominal": float(pct[0]),
                              "p10": float(np.percentile(pct, 10)),
                              "p90": float(np.percentile(pct, 90)),
                              "worst": float(pct.max())},
        reason=None,
    )  # fmt: skip
    return doc


def describe(doc: dict[str, Any]) -> str:
    """The proposal document in a few lines, for the terminal."""
    d, m, now = doc["data"], doc["model"], doc["in_force"]
    lines = [
        f"data: {d['hours']:.2f} h from {d['source']}; used {d['used_hours']:.2f} h "
        f"({100 * d['used_fraction']:.0f} %), {d['setpoint_moves']} setpoint moves, "
        f"{d['upsets']} upsets, {d['tunings']} tuning(s)",
    ]
    for why, s in d["not_used_s"].items():
        lines.append(f"  not used: {why}, {s / 3600.0:.2f} h")
    lines.append(
        f"model (from the same data): K {m['k_pct_per_pct']:.4g} %/%, tau {m['tau_s']:.4g} s, "
        f"tau2 {m['tau2_s']:.3g} s, theta {m['theta_s']:.3g} s; R2 {m['r2']:.4f}, "
        f"{m['windows_used']} windows ({m['windows_left_out']} left out)"
    )
    robust_obj = doc.get("objective", "nominal") == "robust"

    def predicted(t: dict[str, Any]) -> str:
        if not robust_obj or "predicted_robust" not in t:
            return f"predicted IAE {t['predicted_iae_s']:.1f} s"
        r = t["predicted_robust"]
        return (f"predicted robust merit {r['merit']:.1f} s: IAE {r['iae_nominal']:.1f} / "
                f"{r['iae_valve50']:.1f} / {r['iae_flowkp50']:.1f} s nominal / valve 50 % / "
                f"flow Gain halved, load step {r['load_iae'] / r['load_limit']:.2f} x SIMC's"
                + ("" if r["excess"] <= 0 else f", {r['excess']:.1f} % over the constraints"))  # fmt: skip

    lines.append(f"in force: kp {now['kp']:.4g}, ki {now['ki']:.4g} 1/s, kd {now['kd']:.4g} s "
                 f"(Ms {now['ms']:.2f}, {predicted(now)})")  # fmt: skip
    p = doc["proposed"]
    if p is None:
        lines.append(f"no proposal: {doc['reason']}")
        return "\n".join(lines)
    c = doc["predicted_change_pct"]
    lines.append(f"proposed: kp {p['kp']:.4g}, ki {p['ki']:.4g} 1/s, kd {p['kd']:.4g} s "
                 f"(Ms {p['ms']:.2f}, {predicted(p)}; {p['how']})")  # fmt: skip
    what = "robust merit" if robust_obj else "evaluation's IAE"
    lines.append(f"predicted change in the {what}: {c['nominal']:+.1f} % "
                 f"(bootstrap {c['p10']:+.1f} .. {c['p90']:+.1f} %, worst {c['worst']:+.1f} %)")  # fmt: skip
    return "\n".join(lines)
