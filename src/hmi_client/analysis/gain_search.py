"""Black-box search of PID gains: the best PID a loop allows, and Bayesian-optimisation tuning.

The objective is whatever the caller measures for a tuning (here: the paper's evaluation
sequence run on the PLC, its normalised IAE averaged over the steps), subject to an overshoot
limit. The search is Bayesian optimisation with a Gaussian-process surrogate (optuna's
``GPSampler``, the overshoot limit as a trial constraint) over log-scaled kp, ki and kd; the first
trials are a seeded quasi-random design, or tunings the caller enqueues (e.g. SIMC).

- ``hmi-client tune best --budget 60``: the oracle, "the best PID this loop allows" for the
  benchmark: as many evaluations as it takes.
- ``hmi-client tune bo --budget 15``: the peer a control engineer would pick instead of RL,
  with the same experiment budget as the agent's 15 training episodes.

``GainSearch`` is the pure ask/tell core (no I/O); ``search`` drives it with an async objective.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field

import optuna

from hc900 import PidGains

Objective = Callable[[PidGains], Awaitable[tuple[float, float]]]  # gains -> (iae, os_pct)


@dataclass(frozen=True)
class SearchSpace:
    """Log-uniform ranges of the gains."""

    kp: tuple[float, float] = (0.5, 10.0)  # % per %
    ki: tuple[float, float] = (1e-3, 0.1)  # 1/s
    kd: tuple[float, float] = (1e-3, 3.0)  # s

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            lo, hi = getattr(self, name)
            if not 0 < lo < hi:
                raise ValueError(f"search space {name}: need 0 < low < high, got {lo}, {hi}")


@dataclass(frozen=True)
class Trial:
    number: int
    gains: PidGains
    iae: float
    os_pct: float
    feasible: bool

    def as_dict(self) -> dict[str, float | int | bool]:
        return {"trial": self.number, **self.gains.model_dump(), "iae": self.iae,
                "os_pct": self.os_pct, "feasible": self.feasible}  # fmt: skip


@dataclass
class GainSearch:
    """Ask for a tuning, tell what it gave; ``best`` is the lowest IAE with %OS <= ``max_os``
    (the lowest overshoot if no trial met the limit)."""

    budget: int
    max_os: float = 8.0
    seed: int = 0
    space: SearchSpace = field(default_factory=SearchSpace)
    start: Sequence[PidGains] = ()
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
                independent_sampler=optuna.samplers.QMCSampler(seed=self.seed, scramble=True),
                warn_independent_sampling=False,
            )
        self._study = optuna.create_study(direction="minimize", sampler=sampler)
        for g in self.start:
            self._study.enqueue_trial({"kp": g.kp, "ki": g.ki, "kd": max(g.kd, self.space.kd[0])})
        self._pending: optuna.Trial | None = None

    @property
    def done(self) -> bool:
        return len(self.trials) >= self.budget

    def ask(self) -> PidGains:
        if self._pending is not None:
            raise RuntimeError("tell() the last tuning before asking for another")
        t = self._study.ask()
        s = self.space
        g = PidGains(
            kp=t.suggest_float("kp", *s.kp, log=True),
            ki=t.suggest_float("ki", *s.ki, log=True),
            kd=t.suggest_float("kd", *s.kd, log=True),
        )
        self._pending = t
        return g

    def tell(self, gains: PidGains, iae: float, os_pct: float) -> Trial:
        t = self._pending
        if t is None:
            raise RuntimeError("ask() before tell()")
        self._pending = None
        value = iae if math.isfinite(iae) else 1e9
        os_ = os_pct if math.isfinite(os_pct) else 1e9
        t.set_user_attr("os_pct", os_)
        t.set_constraint("os_pct", os_ - self.max_os)  # feasible where <= 0
        self._study.tell(t, value)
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
    start: Sequence[PidGains] = (),
    on_trial: Callable[[Trial], None] | None = None,
) -> GainSearch:
    """Run ``budget`` evaluations of ``objective``; returns the search (``.best``, ``.trials``)."""
    gs = GainSearch(budget, max_os, seed, space or SearchSpace(), start)
    while not gs.done:
        g = gs.ask()
        iae, os_pct = await objective(g)
        trial = gs.tell(g, iae, os_pct)
        if on_trial is not None:
            on_trial(trial)
    return gs
