"""A tuning's robust merit: its evaluation over the conditions the plant drifts to, and its
rejection of a load.

The paper judges a tuning on its nominal setpoint steps and then, apart, under two changed
plants (the outflow valve at 50 %, the flow loop's Gain halved). A tuning chosen on the nominal
steps alone buys its speed with a slow mode (too little integral action) that the nominal plant
hides and a changed plant exposes: on the paper's rig the nominal best PID's IAE rises 3.5 times
with the valve at 50 %. So the merit here is the mean evaluation IAE over the three conditions,
under two constraints:

- **overshoot**: % OS at most ``MAX_OS_PCT[condition]`` (10 nominal, 20 perturbed: at the
  halved flow Gain every tuning studied overshoots more than 10 %);
- **load rejection**: the integrated absolute error of a load step at a fixed setpoint (the
  outflow valve 100 -> 70 % and back) no worse than a reference tuning's on the same plant:
  SIMC PI with Tc = 20 s (``REFERENCE_TC_S``), the paper's baseline, from the plant's own step
  test (Tc = 2 theta was tried as a reference that scales with the tank: on 14 of the 20
  held-out tanks the robust best it allowed then rejected the load worse than SIMC Tc = 20,
  while with Tc = 20 s the robust best costs 1.5 % more in median, 10 % at most, and meets it
  on 19; docs/design-notes.md). For a unit load at the
  process input the integrated error of a PI loop is 1/ki, which is why a small ki fails here
  whatever the setpoint steps say.

:class:`RobustScore` holds one tuning's outcomes; its ``excess`` (how far over the constraints,
in % units) is what ``loopmath.oracle.Oracle.tell`` takes as the constraint to meet.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from hc900 import Tuning
from loopmath import identify
from loopmath.fopdt import FitError, StepData, StepFit
from loopmath.fopdt import fit as fopdt_fit
from loopmath.model import LoopModel
from loopmath.oracle import box_starts, feasible_gains, starts_from_models
from loopmath.tuning_rules import amigo_pid, simc_pi

CONDITIONS: tuple[str, ...] = ("nominal", "valve50", "flowkp50")
MAX_OS_PCT: Mapping[str, float] = {"nominal": 10.0, "valve50": 20.0, "flowkp50": 20.0}
REFERENCE_TC_S = 20.0  # the load reference's closed-loop time constant: the paper's SIMC Tc = 20 s
# One % of load IAE over the reference's weighs as much as one % of overshoot over its limit.
LOAD_EXCESS_PER_PCT = 1.0
# The reference itself, run in another batch, differs from its limit in the last bits.
LOAD_RTOL = 1e-9
# A measured run (the HMI's, through the PLC, with the level's noise) repeats to about this:
# the load IAE to 1 %, the % OS to half a point (the rig's robust best, at its 20 % limit on
# the batch, measured 20.17 through the study's noisy PLC).
MEASURED_LOAD_RTOL = 0.01
MEASURED_OS_TOL = 0.5


@dataclass(frozen=True)
class Outcome:
    """One condition's evaluation: the mean normalised IAE (s) and % OS of its four steps."""

    iae: float
    os_pct: float


@dataclass(frozen=True)
class RobustScore:
    """A tuning's outcomes under ``CONDITIONS`` and on the load step.

    ``load_iae`` and ``load_limit`` are in PV units times s (cm s on the rig); ``load_limit``
    is the reference tuning's load IAE (``math.inf``: no load constraint). ``iae_limits``, if
    given, caps each condition's IAE too (the reference's: "no worse than SIMC Tc = 20 under
    any single condition"), its excess counted as the load's is."""

    outcomes: Mapping[str, Outcome]
    load_iae: float
    load_limit: float = math.inf
    load_rtol: float = LOAD_RTOL  # how far over the limit still counts as meeting it
    os_tol: float = 0.0  # % OS points over a limit that still count as meeting it
    iae_limits: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        missing = [c for c in CONDITIONS if c not in self.outcomes]
        if missing:
            raise ValueError(f"a robust score needs every condition; missing {missing}")

    @property
    def merit(self) -> float:
        """The mean IAE over the conditions (what the robust oracle minimises)."""
        return sum(_finite(self.outcomes[c].iae) for c in CONDITIONS) / len(CONDITIONS)

    @property
    def worst_os_pct(self) -> float:
        return max(_finite(self.outcomes[c].os_pct) for c in CONDITIONS)

    @property
    def load_ratio(self) -> float:
        """Load IAE over the reference's (<= 1: at least as good)."""
        if not math.isfinite(self.load_limit):
            return 0.0
        return _finite(self.load_iae) / self.load_limit

    @property
    def excess(self) -> float:
        """How far over the constraints, in % (0: feasible): each condition's % OS over its
        limit, plus the load IAE's % over the reference's (and, with ``iae_limits``, each
        condition's IAE % over its cap)."""
        over = sum(max(0.0, _finite(self.outcomes[c].os_pct) - MAX_OS_PCT[c] - self.os_tol)
                   for c in CONDITIONS)  # fmt: skip
        ratios = [self.load_ratio]
        if self.iae_limits is not None:
            ratios += [_finite(self.outcomes[c].iae) / self.iae_limits[c] for c in CONDITIONS]
        for r in ratios:
            over += LOAD_EXCESS_PER_PCT * 100.0 * (r - 1.0) if r > 1.0 + self.load_rtol else 0.0
        return over

    @property
    def feasible(self) -> bool:
        return self.excess <= 0.0

    def as_dict(self) -> dict[str, float | None]:
        """Every number, as JSON holds it (no load limit: None; the caps, if any, as cap_*)."""
        out: dict[str, float | None] = {"merit": self.merit}
        for c in CONDITIONS:
            out[f"iae_{c}"] = self.outcomes[c].iae
            out[f"os_{c}"] = self.outcomes[c].os_pct
        limit = self.load_limit if math.isfinite(self.load_limit) else None
        out |= {"load_iae": self.load_iae, "load_limit": limit, "excess": self.excess}
        if self.iae_limits is not None:
            out |= {f"cap_{c}": self.iae_limits[c] for c in CONDITIONS}
        return out


def reference_pi(fopdt: StepFit, *, tc_s: float | None = None) -> Tuning:
    """The load step's reference: SIMC PI from the FOPDT model with Tc = ``tc_s`` (default
    ``REFERENCE_TC_S``, the paper's 20 s)."""
    tc = REFERENCE_TC_S if tc_s is None else tc_s
    return simc_pi(fopdt.k_pct, fopdt.tau, fopdt.theta, tc).gains


def settling_pi(fopdt: StepFit) -> Tuning:
    """SIMC PI with Tc = 2 theta (at least 2 s): a tuning that settles whatever the dead time,
    slower than the reference where theta is long (a safe start, not a reference)."""
    return reference_pi(fopdt, tc_s=2.0 * max(fopdt.theta, 1.0))


def robust_starts(
    fopdt: StepFit,
    sopdt: StepFit | None,
    reference: Tuning,
    *,
    out_pct: float | None = None,
    screen: int = 0,
    seed: int = 0,
) -> list[Tuning]:
    """The robust search's starts: AMIGO and the reference SIMC (tunings with the integral
    action a load needs), the nominal search's (the second-lag model's optima, SIMC Tc = theta
    and 2 theta: ``starts_from_models``), then ``screen`` tunings spread around the reference
    (``box_starts``)."""
    out = [reference]
    if fopdt.theta > 0:
        a = amigo_pid(fopdt.k_pct, fopdt.tau, fopdt.theta)
        out.insert(0, feasible_gains(a.kp, a.ki, a.kd))
    out += starts_from_models(
        fopdt, sopdt, max_os=MAX_OS_PCT["nominal"], out_pct=out_pct
    )
    return out + box_starts(reference, fopdt.theta, screen, seed=seed)


# ----- the same merit on an identified model (the offline proposal's) -----------------------
@dataclass(frozen=True)
class ModelCondition:
    """A condition of ``CONDITIONS`` as it changes an identified model K e^{-theta s} /
    ((tau s + 1)(tau2 s + 1)) (K in % of span per % of output) and its operating output.

    Calibrated on the batched rig (the step test refitted under each condition, the rig and 7
    held-out tanks, docs/design-notes.md): the outflow valve from fully open to 50 % doubles K
    and tau at the same level (measured x2.00 and x2.01 on the rig; a tank whose valve runs at
    v0 % sees x v0 / 50) and halves the output that holds the level; the flow loop's Gain
    halved adds 7.5-8.4 s to the second lag (the inner loop twice as slow) and leaves K, tau
    and theta within 1 s."""

    name: str
    outflow_factor: float = 1.0  # the outflow at the same level, times this: K, tau / it
    tau2_add_s: float = 0.0

    def apply(self, m: LoopModel, out_pct: float) -> tuple[LoopModel, float]:
        f = self.outflow_factor
        changed = m.model_copy(update={"k": m.k / f, "tau": m.tau / f, "tau2": m.tau2 + self.tau2_add_s})
        return changed, out_pct * f


MODEL_CONDITIONS: Mapping[str, ModelCondition] = {
    "nominal": ModelCondition("nominal"),
    "valve50": ModelCondition("valve50", outflow_factor=0.5),
    "flowkp50": ModelCondition("flowkp50", tau2_add_s=8.0),
}
LOAD_PCT_OF_OUT = 30.0  # the load step: the outflow valve to 0.7 of its opening, 30 % less out
LOAD_HOLD_S = 1200.0  # at each opening, or four of the model's tau if longer
# The model search's margin under the overshoot limits: a model without the rig's fast lags
# predicts 1 to 7 points less overshoot than the rig shows (bench.offline).
MODEL_OS_MARGIN = 3.0


def half_rule(m: LoopModel) -> StepFit:
    """Skogestad's half rule: the second lag's half to the dead time, half to the lag."""
    return StepFit(k=m.k, tau=m.tau + m.tau2 / 2.0, theta=m.theta + m.tau2 / 2.0, rms=0.0, r2=1.0)


def model_load_hold_s(m: LoopModel) -> float:
    return max(LOAD_HOLD_S, 4.0 * m.tau)


def model_load_iae(g: Tuning, m: LoopModel, out_pct: float, dt: float = 1.0) -> float:
    """The load step's IAE on the model (% of span x s)."""
    return identify.predicted_load_iae(
        g.kp, g.ki, g.kd, m, out_pct=out_pct, load_pct=LOAD_PCT_OF_OUT / 100.0 * out_pct,
        hold_s=model_load_hold_s(m), dt=dt,
    )  # fmt: skip


# The step test a model's reference is fitted to: 1.5 of its lags and its dead time, as
# twotank.batch.step_test records 1.5 of a tank's lag (and at least this many samples of 1 s).
MODEL_STEP_TAUS = 1.5
MODEL_STEP_MIN_S = 60


def model_step_fopdt(m: LoopModel) -> StepFit:
    """The FOPDT model a step test on ``m`` fits (``loopmath.fopdt.fit`` on its noise-free step
    response over ``MODEL_STEP_TAUS`` of its lags and dead time, sampled each second): what a
    plant's own step test would give SIMC. Where no FOPDT fits that record (a model whose
    second lag is the longer, as one episode can identify), the half rule's FOPDT."""
    n = max(MODEL_STEP_MIN_S, int(MODEL_STEP_TAUS * (m.tau + m.tau2 + m.theta)))
    t = np.arange(1, n + 1, dtype=np.float64)
    try:
        return fopdt_fit([StepData(t, m.step(t, 1.0), 1.0, 0.0)])
    except FitError:
        return half_rule(m)


def model_reference(m: LoopModel) -> Tuning:
    """The load step's reference on a model: SIMC PI, Tc = ``REFERENCE_TC_S``, on the FOPDT a
    step test on the model fits (:func:`model_step_fopdt`), as the reference on a plant is
    SIMC on its step test's FOPDT. On the rig's step-test second-lag model this is (2.917,
    0.02413), within 0.3 % and 1.2 % of the rig's own SIMC Tc = 20 (2.909, 0.02385); the half
    rule's FOPDT, which the reference was before, gave (3.217, 0.02915): 22 % more ki (18-39 %
    on the identified models of seven held-out tanks), and offline proposals over their
    overshoot limits on 11 of the 20 held-out tanks (bench.robust, docs/design-notes.md)."""
    return reference_pi(model_step_fopdt(m))


def model_score(
    g: Tuning, m: LoopModel, out_pct: float, load_limit: float, *, dt: float = 1.0,
    os_tol: float | None = None, iae_limits: Mapping[str, float] | None = None,
) -> RobustScore:  # fmt: skip
    """The robust score the model predicts: the paper's evaluation under each condition
    (``MODEL_CONDITIONS``, ``identify.predicted_evaluation``) and the load step against
    ``load_limit`` (the reference's ``model_load_iae`` on the same model); ``os_tol`` below 0
    holds the overshoot ``MODEL_OS_MARGIN`` points under its limits; ``iae_limits`` caps each
    condition's IAE (:class:`RobustScore`)."""
    out: dict[str, Outcome] = {}
    for c in CONDITIONS:
        mc, op = MODEL_CONDITIONS[c].apply(m, out_pct)
        out[c] = Outcome(*identify.predicted_evaluation(g.kp, g.ki, g.kd, mc, out_pct=op, dt=dt))
    tol = -MODEL_OS_MARGIN if os_tol is None else os_tol
    return RobustScore(out, model_load_iae(g, m, out_pct, dt), load_limit, os_tol=tol,
                       iae_limits=iae_limits)  # fmt: skip


def model_caps(m: LoopModel, out_pct: float, dt: float = 1.0) -> tuple[float, dict[str, float]]:
    """What the reference (:func:`model_reference`) does on ``m``: its load IAE (the load
    step's limit) and each condition's evaluation IAE (the caps of "no worse than SIMC Tc =
    20 under any single condition")."""
    sc = model_score(model_reference(m), m, out_pct, math.inf, dt=dt)
    return sc.load_iae, {c: sc.outcomes[c].iae for c in CONDITIONS}


def _finite(x: float) -> float:
    """A diverged loop's NaN or inf as a large finite number, so that it ranks last."""
    return x if math.isfinite(x) else 1e9
