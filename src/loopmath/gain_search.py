"""Bayesian-optimisation tuning of PID gains: the peer a control engineer would pick instead of RL.

The objective is whatever the caller measures for a tuning (here: the paper's evaluation
sequence run on the PLC, its normalised IAE averaged over the steps), subject to an overshoot
limit. The search is Bayesian optimisation with a Gaussian-process surrogate (optuna's
``GPSampler``, the overshoot limit as a trial constraint) over log-scaled kp, ki and kd; the first
trials are seeded random draws, or tunings the caller enqueues (e.g. SIMC).

``hmi-client tune bo --budget 15`` runs it with the same experiment budget as the agent's 15
training episodes. The best PID a loop allows (``hmi-client tune best``, the study's oracle) is
:mod:`loopmath.oracle`'s direct search: as the oracle, this search (40 evaluations, two thirds
of them Bayesian) stopped at (7.12, 0.0025, 20) on the paper's rig, against its kd bound, 19 %
above the best (IAE 21.8 against 18.3, noise-free).

``GainSearch`` is the pure ask/tell core (no I/O); ``search`` drives it with an async objective.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field

import optuna

from hc900 import Tuning

Objective = Callable[[Tuning], Awaitable[tuple[float, float]]]  # gains -> (iae, os_pct)


@dataclass(frozen=True)
class SearchSpace:
    """Log-uniform ranges of kp, of ki / kp (the HC900's Reset / 60, so that every tuning tried
    is one the controller accepts: Reset 0.02 to 1.2 repeats/min) and of kd."""

    kp: tuple[float, float] = (0.5, 10.0)  # % per %
    ki_over_kp: tuple[float, float] = (0.021 / 60, 1.2 / 60)  # 1/s (0.021: float32 of 0.02 < 0.02)
    kd: tuple[float, float] = (1e-3, 20.0)  # s: the agent's own bound ([agent.bounds])

    def __post_init__(self) -> None:
        for name in ("kp", "ki_over_kp", "kd"):
            lo, hi = getattr(self, name)
            if not 0 < lo < hi:
                raise ValueError(f"search space {name}: need 0 < low < high, got {lo}, {hi}")

    def distributions(self) -> dict[str, optuna.distributions.BaseDistribution]:
        rng: dict[str, tuple[float, float]] = {
            "kp": self.kp, "ki_over_kp": self.ki_over_kp, "kd": self.kd
        }  # fmt: skip
        return {
            n: optuna.distributions.FloatDistribution(lo, hi, log=True)
            for n, (lo, hi) in rng.items()
        }

    def params(self, g: Tuning) -> dict[str, float]:
        """``g`` as the search's parameters, clipped into the space."""

        def clip(name: str, x: float) -> float:
            lo, hi = getattr(self, name)
            return float(min(max(x, lo), hi))

        kp = clip("kp", g.kp)
        return {"kp": kp, "ki_over_kp": clip("ki_over_kp", g.ki / kp), "kd": clip("kd", g.kd)}

    @staticmethod
    def gains(p: dict[str, float]) -> Tuning:
        """The tuning of the search's parameters (the inverse of ``params`` inside the space)."""
        return Tuning(kp=p["kp"], ki=p["kp"] * p["ki_over_kp"], kd=p["kd"])


@dataclass(frozen=True)
class Trial:
    number: int
    gains: Tuning
    iae: float
    os_pct: float
    feasible: bool

    def as_dict(self) -> dict[str, float | int | bool]:
        return {"trial": self.number, **self.gains.pid_dict(), "iae": self.iae,
                "os_pct": self.os_pct, "feasible": self.feasible}  # fmt: skip


@dataclass
class GainSearch:
    """Ask for a tuning, tell what it gave; ``best`` is the lowest IAE with %OS <= ``max_os``
    (the lowest overshoot if no trial met the limit)."""

    budget: int
    max_os: float = 8.0
    seed: int = 0
    space: SearchSpace = field(default_factory=SearchSpace)
    start: Sequence[Tuning] = ()
    startup_trials: int = 5
    trials: list[Trial] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError("budget must be at least 1 evaluation")
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            sampler = optuna.samplers.GPSampler(
                seed=self.seed,
                n_startup_trials=max(1, min(self.startup_trials, self.budget)),
                independent_sampler=optuna.samplers.RandomSampler(seed=self.seed),
                warn_independent_sampling=False,
            )
        self._study = optuna.create_study(direction="minimize", sampler=sampler)
        for g in self.start:
            self._study.enqueue_trial(self.space.params(g))
        self._pending: optuna.Trial | None = None

    @property
    def done(self) -> bool:
        return len(self.trials) >= self.budget

    def ask(self) -> Tuning:
        if self._pending is not None:
            raise RuntimeError("tell() the last tuning before asking for another")
        t = self._study.ask(fixed_distributions=self.space.distributions())
        p = t.params
        g = self.space.gains(p)
        self._pending = t
        return g

    def tell(self, gains: Tuning, iae: float, os_pct: float) -> Trial:
        t = self._pending
        if t is None:
            raise RuntimeError("ask() before tell()")
        self._pending = None
        trial = self.record(gains, iae, os_pct)
        t.set_user_attr("os_pct", trial.os_pct)
        t.set_constraint("os_pct", trial.os_pct - self.max_os)  # feasible where <= 0
        self._study.tell(t, trial.iae)
        return trial

    def record(self, gains: Tuning, iae: float, os_pct: float) -> Trial:
        value = iae if math.isfinite(iae) else 1e9
        os_ = os_pct if math.isfinite(os_pct) else 1e9
        trial = Trial(len(self.trials) + 1, gains, value, os_, os_ <= self.max_os)
        self.trials.append(trial)
        return trial

    @property
    def best(self) -> Trial:
        if not self.trials:
            raise RuntimeError("no trial yet")
        feasible = [t for t in self.trials if t.feasible]
        if feasible:
            return min(feasible, key=lambda t: t.iae)
        return min(self.trials, key=lambda t: t.os_pct)


async def search(
    objective: Objective,
    budget: int,
    *,
    max_os: float = 8.0,
    seed: int = 0,
    space: SearchSpace | None = None,
    start: Sequence[Tuning] = (),
    on_trial: Callable[[Trial], None] | None = None,
) -> GainSearch:
    """Run ``budget`` evaluations of ``objective`` by Bayesian optimisation; returns the search
    (``.best``, ``.trials``)."""
    gs = GainSearch(budget, max_os, seed, space or SearchSpace(), start)
    while not gs.done:
        g = gs.ask()
        iae, os_pct = await objective(g)
        trial = gs.tell(g, iae, os_pct)
        if on_trial is not None:
            on_trial(trial)
    return gs
