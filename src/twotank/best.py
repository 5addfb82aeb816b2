"""Each tank's best PID, by the oracle (``loopmath.oracle``) on the batched simulator.

One oracle per tank, run in lockstep: each round's asks (one per tank still searching) are
evaluated in one batch (``batch.evaluate``, noise-free, the paper's evaluation), so that a
thousand tanks cost little more wall time per round than one. The oracle starts from the
tank's step-test models (``starts_from_models``). Serves ``bench.oracle``, ``bench.meta`` and
the pretraining's privileged teacher (``rl_agent.pretrain``).

``robust_oracles`` runs the same search on the robust merit (``loopmath.robust``): the mean IAE
over the paper's three conditions, with the overshoot limits and a load step no worse than the
reference SIMC tuning's (Tc = 20 s from the tank's own step test, or as given).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from hc900 import Tuning
from loopmath.fopdt import StepModels
from loopmath.oracle import Oracle, starts_from_models
from loopmath.robust import (
    CONDITIONS,
    MAX_OS_PCT,
    Outcome,
    RobustScore,
    reference_pi,
    settling_pi,
)
from loopmath.robust import robust_starts as starts
from twotank import batch
from twotank.tank import Tank

MAX_OS = 8.0  # % overshoot the best PID may have on the evaluation
CHUNK = 1024  # evaluations per batch
# The robust search on the batch: on the paper's rig 128 spread starts and four compass
# searches find the best that 512 starts and eight searches find (31.74), where one search
# from the model's starts stops 7 % above it.
ROBUST_SCREEN = 128
ROBUST_RESTARTS = 3
ROBUST_BUDGET = 600


def quiet(t: Tank) -> Tank:
    """The tank without measurement noise (what a reference is judged on)."""
    return t.model_copy(update={"noise_cm": 0.0})


def evaluate_many(
    jobs: Sequence[tuple[int, Tuning]],
    tanks: Sequence[Tank],
    *,
    condition: str = "nominal",
    timing: Mapping[str, float] | None = None,
) -> list[tuple[float, float]]:
    """(IAE, % OS) of each (tank index, tuning) under ``condition``, CHUNK at a time;
    ``timing``: the evaluation's hold_s, settle_s, perturbed_settle_s (``batch.evaluate``)."""
    out: list[tuple[float, float]] = []
    kw: dict[str, Any] = dict(timing or {})
    for i in range(0, len(jobs), CHUNK):
        part = jobs[i : i + CHUNK]
        res = batch.evaluate([tanks[j] for j, _ in part], [g for _, g in part],
                             condition=condition, **kw)  # fmt: skip
        out += [(e.iae, e.os_pct) for e in res]
    return out


def reference_gains(
    models: Sequence[StepModels], tc_s: Sequence[float] | None = None
) -> list[Tuning]:
    """The load step's reference on each tank: SIMC PI from its FOPDT model with Tc =
    ``tc_s[i]`` (default ``loopmath.robust.REFERENCE_TC_S``, the paper's 20 s)."""
    tcs: Sequence[float | None] = [None] * len(models) if tc_s is None else tc_s
    return [
        reference_pi(m.fopdt, tc_s=tc) for m, tc in zip(models, tcs, strict=True)
    ]


def robust_scores(
    jobs: Sequence[tuple[int, Tuning]],
    tanks: Sequence[Tank],
    load_limits: Sequence[float],
    *,
    iae_limits: Sequence[Mapping[str, float]] | None = None,
    os_tol: float = 0.0,
    load_hold_s: float | None = None,
    timing: Mapping[str, float] | None = None,
) -> list[RobustScore]:
    """The robust score of each (tank index, tuning): the evaluation under each condition (its
    ``timing``, as ``evaluate_many``) and the load step (held ``load_hold_s``, default
    ``batch.load_hold_s`` of all ``tanks``), against ``load_limits[tank index]`` and, if
    given, each condition's cap ``iae_limits[tank index]`` (``RobustSearch.iae_limits``);
    ``os_tol`` below 0 holds the overshoot that many points under its limits."""
    hold = batch.load_hold_s(tanks) if load_hold_s is None else load_hold_s
    by = {c: evaluate_many(jobs, tanks, condition=c, timing=timing) for c in CONDITIONS}
    loads: list[float] = []
    for i in range(0, len(jobs), CHUNK):
        part = jobs[i : i + CHUNK]
        loads += batch.load_step([tanks[j] for j, _ in part], [g for _, g in part], hold_s=hold)
    return [
        RobustScore({c: Outcome(*by[c][n]) for c in CONDITIONS}, loads[n], load_limits[j],
                    os_tol=os_tol, iae_limits=None if iae_limits is None else iae_limits[j])
        for n, (j, _) in enumerate(jobs)
    ]  # fmt: skip


def reference_caps(
    tanks: Sequence[Tank], refs: Sequence[Tuning], timing: Mapping[str, float] | None = None
) -> list[dict[str, float]]:
    """Each tank's reference tuning's evaluation IAE under each condition (its ``timing``):
    the caps of "no worse than SIMC Tc = 20 under any single condition"."""
    jobs = list(enumerate(refs))
    by = {c: evaluate_many(jobs, tanks, condition=c, timing=timing) for c in CONDITIONS}
    return [{c: by[c][j][0] for c in CONDITIONS} for j in range(len(tanks))]


class RobustSearch(NamedTuple):
    """The robust oracles of ``robust_oracles`` and what they were judged against, per tank."""

    oracles: list[Oracle]
    load_limits: list[float]  # the reference's load IAE, cm s
    iae_limits: list[dict[str, float]] | None  # its IAE under each condition (None: no caps)
    os_tol: float = 0.0  # below 0: the overshoot held that many points under its limits

    def scores(
        self, jobs: Sequence[tuple[int, Tuning]], tanks: Sequence[Tank],
        timing: Mapping[str, float] | None = None,
    ) -> list[RobustScore]:  # fmt: skip
        """``robust_scores`` of ``jobs`` against these limits (the oracles' own judgement)."""
        return robust_scores(jobs, tanks, self.load_limits, iae_limits=self.iae_limits,
                             os_tol=self.os_tol, timing=timing)  # fmt: skip


def robust_starts(
    model: StepModels, tank: Tank, reference: Tuning, screen: int = 0
) -> list[Tuning]:
    """The robust search's starts on ``tank`` (``loopmath.robust.robust_starts``)."""
    return starts(
        model.fopdt, model.sopdt, reference, out_pct=tank.operating_out_pct,
        screen=screen,
    )  # fmt: skip


def robust_oracles(
    tanks: Sequence[Tank],
    models: Sequence[StepModels],
    budget: int = ROBUST_BUDGET,
    *,
    reference_tc_s: Sequence[float] | None = None,
    screen: int = ROBUST_SCREEN,
    restarts: int = ROBUST_RESTARTS,
    timing: Mapping[str, float] | None = None,
    caps: bool = True,
) -> RobustSearch:
    """One robust oracle per tank (noise-free: pass quiet tanks) in lockstep to its budget:
    each trial's IAE is the robust merit, its % OS the worst condition's, its excess the
    robust score's. Its starts are ``robust_starts`` and ``screen`` tunings spread around the
    reference (``box_starts``); after the first compass search, ``restarts`` more from the
    next-best starts. ``timing``: the evaluation's (``evaluate_many``). With ``caps`` (the
    default), a trial is also held to the reference's IAE under each condition ("no worse
    than SIMC Tc = 20 under any single condition"; without, the best on 4 of the 20 held-out
    tanks was worse than it with the valve at 50 % or nominally). Returns the oracles with
    each tank's reference load IAE (cm s) and caps."""
    refs = reference_gains(models, reference_tc_s)
    hold = batch.load_hold_s(tanks)
    limits = batch.load_step(tanks, refs, hold_s=hold)
    iae_caps = reference_caps(tanks, refs, timing) if caps else None
    os_ = [
        Oracle(
            budget=budget, max_os=MAX_OS_PCT["nominal"], restarts=restarts,
            starts=robust_starts(m, t, r, screen),
        )
        for t, m, r in zip(tanks, models, refs, strict=True)
    ]  # fmt: skip
    return _in_lockstep(RobustSearch(os_, limits, iae_caps), tanks, timing)


def _in_lockstep(
    search: RobustSearch, tanks: Sequence[Tank], timing: Mapping[str, float] | None = None
) -> RobustSearch:
    """``search``'s oracles run to their ends in lockstep: each round's asks (one per tank
    still searching) scored in one batch against its limits (``RobustSearch.scores``)."""
    os_ = search.oracles
    while not all(o.done for o in os_):
        asks = [(j, os_[j].ask()) for j, o in enumerate(os_) if not o.done]
        for (j, g), sc in zip(asks, search.scores(asks, tanks, timing), strict=True):
            os_[j].tell(g, sc.merit, sc.worst_os_pct, excess=sc.excess)
    return search


POLISH_STEP = 0.1  # the margin search's first compass step, in log-gain (a factor 1.1)


def robust_margin(
    tanks: Sequence[Tank],
    models: Sequence[StepModels],
    starts: Sequence[Tuning],
    budget: int,
    *,
    os_margin: float,
    iae_margin: float,
) -> RobustSearch:
    """The robust best held inside its constraints by a margin: from ``starts[i]`` (each
    tank's robust best), a short compass search (``budget`` evaluations, first step
    ``POLISH_STEP``) on the robust merit with each overshoot limit ``os_margin`` points lower
    and the reference's load IAE and each condition's IAE (the caps) times ``1 - iae_margin``.
    A tuner that learns a target on the constraints' edge, as the robust best is, crosses them
    as often as not; this target leaves it the room its own error needs (the pretraining's
    teacher, ``rl_agent.pretrain``). Returns the searches with the tightened limits."""
    refs = reference_gains(models)
    hold = batch.load_hold_s(tanks)
    f = 1.0 - iae_margin
    limits = [f * x for x in batch.load_step(tanks, refs, hold_s=hold)]
    caps = [{c: f * v for c, v in d.items()} for d in reference_caps(tanks, refs)]
    os_ = [
        Oracle(budget=budget, max_os=MAX_OS_PCT["nominal"] - os_margin, starts=[g],
               step=POLISH_STEP)
        for g in starts
    ]  # fmt: skip
    return _in_lockstep(RobustSearch(os_, limits, caps, -os_margin), tanks)


def oracles(
    tanks: Sequence[Tank], models: Sequence[StepModels], budget: int, *, max_os: float = MAX_OS
) -> list[Oracle]:
    """One oracle per tank (noise-free: pass quiet tanks), run in lockstep to its budget."""
    os_ = [
        Oracle(budget=budget, max_os=max_os, starts=starts_from_models(
            m.fopdt, m.sopdt, max_os=max_os, out_pct=t.operating_out_pct))
        for t, m in zip(tanks, models, strict=True)
    ]  # fmt: skip
    while not all(o.done for o in os_):
        live = [j for j, o in enumerate(os_) if not o.done]
        asks = [(j, os_[j].ask()) for j in live]
        for (j, g), (iae, ovs) in zip(asks, evaluate_many(asks, tanks), strict=True):
            os_[j].tell(g, iae, ovs)
    return os_


def safe_start(tank: Tank) -> Tuning:
    """A tuning that settles on ``tank``, from its own step test (noise-free, on the batch):
    SIMC PI with Tc = 2 theta (``loopmath.robust.settling_pi``). What the soft-PLC starts a
    family member on and falls back to (the paper's kp = 4 does not settle on every member: on
    one with 14 s of transport delay it still sat 9.5 cm off its setpoint after ten plant
    hours)."""
    return settling_pi(batch.step_test([quiet(tank)])[0].fopdt)
