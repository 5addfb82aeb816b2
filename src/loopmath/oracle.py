"""The oracle: the best PID a loop allows, found by direct search in at most ~80 evaluations.

The objective is whatever the caller measures for a tuning (the paper's evaluation on the PLC,
or on the batched simulator), minimised subject to an overshoot limit. The search has two
parts, both in log-gains (log kp, log ki, log(kd + 1 s)), so that no step is too large for a
small gain or too small for a large one, kd can reach 0, and no bound short of the
controller's own stops it:

1. **Starts**, evaluated in order: the model's own optima (:func:`model_optimum`: the PID with
   the least IAE on the fitted second-lag model under the overshoot limit and an Ms limit,
   found on the model at no cost to the plant; at Ms 1.6 and at 1.5), then the caller's (the
   tuning in force, SIMC). A direct search is only as good as where it starts. The model's
   unconstrained optimum is a poor start: its kd (58 s on the paper's rig) rings on the rig,
   whose fast dynamics the model does not have; under Ms <= 1.6 (the best PID's own Ms on that
   model) it lands within 2 % of the rig's best.
2. **An adaptive compass search** (Hooke-Jeeves with step expansion) from the best start: poll
   each gain up and down by the step, the last successful direction first; on a success move
   there, try the same move once more, and double the step (to at most ``max_step``); when a
   whole poll fails, halve it. It moves as far as the evaluations call for, so a start far from
   the optimum (kd a factor 30 off) costs evaluations, not the result.

A tuning the HC900 cannot hold (Reset outside 0.02-50 repeats/min, Rate over 10 min) is moved
to the nearest it can. ``Oracle`` is the pure ask/tell core; the HMI drives it over the PLC
(``hmi-client tune best``), the benchmarks over the batched simulator, many tanks at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from hc900 import Tuning
from hc900.tuning import ki_range
from loopmath.closed_loop import overshoot_pct, step_response
from loopmath.fopdt import StepFit
from loopmath.sensitivity import frequencies, max_sensitivity
from loopmath.tuning_rules import simc_pi

# The HC900's limits on a tuning (hc900-modbus.md): Gain 0.1-1000, Reset 0.02-50 repeats/min,
# Rate 0-10 min; and a floor on kd so that log kd exists (1e-3 s of derivative is none).
KP_RANGE = (0.1, 1000.0)
KD_RANGE = (0.0, 600.0)  # s; the upper end is kp * 10 min at kp = 1
KD0_S = 1.0  # the search's kd coordinate is log(kd + KD0_S): kd = 0 is within reach
_LN2 = math.log(2.0)
# IAE per % of overshoot over the limit, in the search's merit: large against the IAE's own
# slope near the limit (a few tenths per %), so the search's optimum is the feasible one.
OS_PENALTY = 20.0
MODEL_MS = (1.6, 1.8, 2.0)  # the Ms limits of the model's optima the search starts from


def merit(iae: float, os_pct: float, max_os: float) -> float:
    """The search's merit: the IAE, plus ``OS_PENALTY`` per % of overshoot over the limit
    (so that an infeasible tuning still says which way the IAE goes; ``Oracle.best`` is the
    best feasible one all the same)."""
    return penalised(iae, max(0.0, os_pct - max_os))


def penalised(iae: float, excess: float) -> float:
    """The IAE plus ``OS_PENALTY`` per % of ``excess`` over the constraints (overshoot over its
    limit, or a robust score's ``loopmath.robust.RobustScore.excess``)."""
    return iae + OS_PENALTY * max(0.0, excess)


def feasible_gains(kp: float, ki: float, kd: float) -> Tuning:
    """The nearest tuning an HC900 holds (ki within its Reset range for this kp, Rate within
    10 min)."""
    kp = min(max(kp, KP_RANGE[0]), KP_RANGE[1])
    lo, hi = ki_range(kp)
    ki = min(max(ki, lo), hi)
    kd = min(max(kd, KD_RANGE[0]), kp * 600.0 * (1 - 1e-6), KD_RANGE[1])
    return Tuning(kp=kp, ki=ki, kd=kd)


@dataclass(frozen=True)
class Evaluated:
    number: int
    gains: Tuning
    iae: float
    os_pct: float
    feasible: bool
    phase: str  # "start" or "search"
    max_os: float = 8.0
    excess: float = 0.0  # how far over the constraints, % (0: feasible)

    @property
    def score(self) -> float:
        """The search's merit (:func:`penalised`)."""
        return penalised(self.iae, self.excess)

    def as_dict(self) -> dict[str, float | int | bool | str]:
        return {"trial": self.number, **self.gains.pid_dict(), "iae": self.iae,
                "os_pct": self.os_pct, "feasible": self.feasible, "phase": self.phase,
                "excess": self.excess}  # fmt: skip


def _better(a: Evaluated, b: Evaluated) -> bool:
    """Is ``a`` a better answer than ``b``: feasible first, then the lower IAE (or merit)."""
    if a.feasible != b.feasible:
        return a.feasible
    return a.iae < b.iae if a.feasible else a.score < b.score


def _log(g: Tuning) -> np.ndarray:
    return np.log([g.kp, max(g.ki, 1e-12), g.kd + KD0_S])


def _gains(x: np.ndarray) -> Tuning:
    kp, ki, kd1 = (float(v) for v in np.exp(x))
    return feasible_gains(kp, ki, max(kd1 - KD0_S, 0.0))


def _same(a: Tuning, b: Tuning) -> bool:
    return bool(np.allclose(_log(a), _log(b), atol=1e-6))


@dataclass
class Oracle:
    """Ask for a tuning, tell what it gave (IAE, % OS); ``best`` is the lowest IAE with
    % OS <= ``max_os`` (the least merit, ``Evaluated.score``, if none met it)."""

    budget: int = 80
    max_os: float = 8.0
    starts: Sequence[Tuning] = ()
    step: float = 0.25  # first compass step, in log-gain (a factor 1.28)
    max_step: float = 2 * _LN2
    min_step: float = 0.01
    # Compass searches after the first, each from the best start not yet searched from, once
    # the last has converged: a robust merit's landscape has several basins (its constraints
    # bind along curved edges that a compass follows poorly), and one search from the best
    # start ends in the nearest of them.
    restarts: int = 0
    trials: list[Evaluated] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError(f"budget must be at least 1 evaluation, not {self.budget}")
        if not self.starts:
            raise ValueError("the oracle needs at least one start")
        queue: list[Tuning] = []
        for g in self.starts:
            f = feasible_gains(g.kp, g.ki, g.kd)
            if not any(_same(f, q) for q in queue):
                queue.append(f)
        self._queue = queue
        self._inc: Evaluated | None = None  # the incumbent: the best merit so far
        self._best: Evaluated | None = None  # the best feasible (the least merit if none)
        self._order = [(i, s) for i in range(3) for s in (1.0, -1.0)]
        self._tried: list[tuple[int, float]] = []  # this poll's directions so far
        self._pending: tuple[Tuning, np.ndarray | None, tuple[int, float] | None] | None = None
        self._pattern: np.ndarray | None = None  # the last successful move, to repeat once
        self._first_step = self.step
        self._centres: list[Tuning] = []  # the starts a compass search has run from
        self._restarts_left = self.restarts

    def _next_centre(self) -> Evaluated | None:
        """The best start not yet searched from (None: no restart left)."""
        if self._restarts_left <= 0:
            return None
        fresh = [
            t for t in self.trials
            if t.phase == "start" and not any(_same(t.gains, c) for c in self._centres)
        ]  # fmt: skip
        return min(fresh, key=lambda t: t.score, default=None)

    @property
    def done(self) -> bool:
        converged = not self._queue and self._inc is not None and self.step < self.min_step
        return len(self.trials) >= self.budget or (converged and self._next_centre() is None)

    @property
    def best(self) -> Evaluated:
        if self._best is None:
            raise RuntimeError("no trial yet")
        return self._best

    def ask(self) -> Tuning:
        if self._pending is not None:
            raise RuntimeError("tell() the last tuning before asking for another")
        if self._queue:
            g = self._queue.pop(0)
            self._pending = (g, None, None)
            return g
        assert self._inc is not None
        if self.step < self.min_step:  # converged: the next start's search
            centre = self._next_centre()
            if centre is None:
                raise RuntimeError("the search is done")
            self._restarts_left -= 1
            self._inc, self.step, self._pattern, self._tried = centre, self._first_step, None, []
            self._centres.append(centre.gains)
        if not self._centres:  # the first search: from the best start
            self._centres.append(self._inc.gains)
        here = _log(self._inc.gains)  # the incumbent, in log-gains
        if self._pattern is not None:  # a success: the same move once more
            x = here + self._pattern
            self._pattern = None
            g = _gains(x)
            if not _same(g, self._inc.gains):
                self._pending = (g, _log(g), None)
                return g
        while True:
            untried = [d for d in self._order if d not in self._tried]
            if not untried:  # a whole poll failed: a finer one
                self.step /= 2.0
                self._tried = []
                continue
            d = untried[0]
            self._tried.append(d)
            x = here.copy()
            x[d[0]] += d[1] * self.step
            g = _gains(x)
            if _same(g, self._inc.gains):  # clipped onto the incumbent: no information
                continue
            self._pending = (g, _log(g), d)
            return g

    def tell(
        self, gains: Tuning, iae: float, os_pct: float, *, excess: float | None = None
    ) -> Evaluated:
        """What ``gains`` (the last ask) gave: its IAE and % OS, and how far over the
        constraints it is (``excess``, % units; default: its % OS over ``max_os``; a robust
        search passes ``RobustScore.excess``, its IAE the robust merit)."""
        if self._pending is None or not _same(gains, self._pending[0]):
            raise RuntimeError("tell() what ask() gave")
        _, x, d = self._pending
        self._pending = None
        ok_iae = iae if math.isfinite(iae) else 1e9
        ok_os = os_pct if math.isfinite(os_pct) else 1e9
        over = max(0.0, ok_os - self.max_os) if excess is None else excess
        over = over if math.isfinite(over) else 1e9
        phase = "start" if x is None else "search"
        t = Evaluated(
            len(self.trials) + 1, gains, ok_iae, ok_os, over <= 0.0, phase, self.max_os, over
        )
        self.trials.append(t)
        improved = self._inc is None or t.score < self._inc.score
        if self._best is None or _better(t, self._best):
            self._best = t
        if improved:
            old = self._inc
            self._inc = t
            if old is not None and x is not None:
                self._pattern = _log(gains) - _log(old.gains)
                self.step = min(self.step * 2.0, self.max_step)
                if d is not None:  # poll this direction first from now on
                    self._order.remove(d)
                    self._order.insert(0, d)
            self._tried = []
        return t


def model_optimum(
    *,
    k: float,
    tau: float,
    theta: float,
    tau2: float = 0.0,
    max_os: float = 8.0,
    max_ms: float = 1.6,
    horizon_s: float = 240.0,
    dt: float = 1.0,
    u_range: float = math.inf,
) -> Tuning:
    """The PID with the least IAE of a setpoint step (normalised, over ``horizon_s``) on the
    model K e^{-theta s} / ((tau s + 1)(tau2 s + 1)) under the PLC's law, with its overshoot
    at most ``max_os`` and its Ms at most ``max_ms``: the model's own optimum (Nelder-Mead in
    log-gains from SIMC with Tc = theta, the limits as penalties). ``k`` in % of the PV span
    per % of output; ``u_range`` the output's room to move (``closed_loop.step_response``):
    a linear model's optimum kicks the output as hard as its gain says, which a real output
    range does not allow (on a slow held-out tank, kp 29 and an IAE 6 times the best)."""
    if k <= 0 or tau <= 0 or theta < 0 or tau2 < 0:
        raise ValueError("the model needs K > 0, tau > 0, theta >= 0 and tau2 >= 0")
    lag = max(theta + tau2, dt)
    w = frequencies(dt, 800)

    def cost(x: np.ndarray) -> float:
        kp, ki, kd = (float(v) for v in np.exp(x))
        y = step_response(kp=kp, ki=ki, kd=kd, k=k, tau=tau, theta=theta, tau2=tau2, dt=dt,
                          horizon_s=horizon_s, u_range=u_range)  # fmt: skip
        if not np.all(np.isfinite(y)) or np.max(np.abs(y)) > 1e4:
            return 1e9
        iae = float(np.sum(np.abs(100.0 - y[1:])) / 100.0 * dt)
        ms = max_sensitivity(kp=kp, ki=ki, kd=kd, k=k, tau=tau, theta=theta, tau2=tau2, dt=dt, w=w)
        return iae + 50.0 * max(0.0, overshoot_pct(y) - max_os) + 200.0 * max(0.0, ms - max_ms)

    kc = tau / (k * 2.0 * lag)  # SIMC, Tc = theta: the fast end
    x0 = np.log([kc, kc / min(tau, 8.0 * lag), max(kc * tau2, 0.1 * kc * lag, 1e-2)])
    res = minimize(cost, x0, method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-4, "maxfev": 600})  # fmt: skip
    kp, ki, kd = (float(v) for v in np.exp(res.x))
    return feasible_gains(kp, ki, kd)


def model_starts(
    *, k: float, tau: float, theta: float, tau2: float = 0.0, max_os: float = 8.0,
    u_range: float = math.inf,
) -> list[Tuning]:  # fmt: skip
    """The oracle's starts from a fitted model: its optima at Ms 1.6, 1.8 and 2.0 (the rig's
    best PIDs lie between: 1.6 on the paper's rig, nearer 2 on tanks with a long sample line)."""
    model = {"k": k, "tau": tau, "theta": theta, "tau2": tau2}
    return [model_optimum(**model, max_os=max_os, max_ms=ms, u_range=u_range) for ms in MODEL_MS]


def starts_from_models(
    fopdt: StepFit,
    sopdt: StepFit | None,
    *,
    max_os: float = 8.0,
    out_pct: float | None = None,
    step_pct: float = 5.0,
) -> list[Tuning]:
    """The oracle's starts from a step test's models (each K in the PID's units as its
    ``k_pct``): the second-lag model's optima (:func:`model_starts`), then SIMC with
    Tc = theta and Tc = 2 theta. ``out_pct`` is the loop's output at rest (%), whose room to
    move for a step of ``step_pct`` % of the span (the evaluation's largest) bounds the
    model's optima; None: unbounded."""
    room = math.inf if out_pct is None else max(min(out_pct, 100.0 - out_pct), 1.0)
    out: list[Tuning] = []
    if sopdt is not None:
        out += model_starts(
            k=sopdt.k_pct, tau=sopdt.tau, theta=sopdt.theta, tau2=sopdt.tau2, max_os=max_os,
            u_range=room * 100.0 / step_pct,
        )  # fmt: skip
    theta = max(fopdt.theta, 1.0)
    out += [simc_pi(fopdt.k_pct, fopdt.tau, fopdt.theta, tc).gains for tc in (theta, 2 * theta)]
    return out


def box_starts(reference: Tuning, theta_s: float, n: int, *, seed: int = 0) -> list[Tuning]:
    """``n`` tunings spread over the region a robust best lies in, around ``reference`` (a
    SIMC PI of the loop): kp from a quarter of its to 8 times, ki from a quarter to 4 times,
    kd from 0 to 4 theta times its kp (a scrambled Sobol sequence in log-gains, seeded)."""
    from scipy.stats import qmc

    if n <= 0:
        return []
    lo = np.log([reference.kp / 4.0, max(reference.ki, 1e-9) / 4.0, KD0_S])
    hi = np.log([reference.kp * 8.0, max(reference.ki, 1e-9) * 4.0,
                 reference.kp * 4.0 * max(theta_s, 1.0) + KD0_S])  # fmt: skip
    x = qmc.scale(qmc.Sobol(3, seed=seed).random(n), lo, hi)
    return [_gains(row) for row in x]
