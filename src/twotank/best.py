"""Each tank's best PID, by the oracle (``loopmath.oracle``) on the batched simulator.

One oracle per tank, run in lockstep: each round's asks (one per tank still searching) are
evaluated in one batch (``batch.evaluate``, noise-free, the paper's evaluation), so that a
thousand tanks cost little more wall time per round than one. The oracle starts from the
tank's step-test models (``starts_from_models``). Serves ``bench.oracle``, ``bench.meta`` and
the pretraining's privileged teacher (``rl_agent.pretrain``).
"""

from __future__ import annotations

from collections.abc import Sequence

from hc900 import PidGains
from loopmath.oracle import Oracle, starts_from_models
from twotank import batch
from twotank.batch import StepModels
from twotank.tank import Tank

MAX_OS = 8.0  # % overshoot the best PID may have on the evaluation
CHUNK = 1024  # evaluations per batch


def quiet(t: Tank) -> Tank:
    """The tank without measurement noise (what a reference is judged on)."""
    return t.model_copy(update={"noise_cm": 0.0})


def evaluate_many(
    jobs: Sequence[tuple[int, PidGains]], tanks: Sequence[Tank]
) -> list[tuple[float, float]]:
    """(IAE, % OS) of each (tank index, tuning), CHUNK at a time on the batch."""
    out: list[tuple[float, float]] = []
    for i in range(0, len(jobs), CHUNK):
        part = jobs[i : i + CHUNK]
        res = batch.evaluate([tanks[j] for j, _ in part], [g for _, g in part])
        out += [(e.iae, e.os_pct) for e in res]
    return out


def oracles(
    tanks: Sequence[Tank], models: Sequence[StepModels], budget: int, *, max_os: float = MAX_OS
) -> list[Oracle]:
    """One oracle per tank (noise-free: pass quiet tanks), run in lockstep to its budget."""
    os_ = [
        Oracle(budget=budget, max_os=max_os, starts=starts_from_models(
            m.fopdt, m.sopdt, span=m.span_cm, max_os=max_os, out_pct=t.operating_out_pct))
        for t, m in zip(tanks, models, strict=True)
    ]  # fmt: skip
    while not all(o.done for o in os_):
        live = [j for j, o in enumerate(os_) if not o.done]
        asks = [(j, os_[j].ask()) for j in live]
        for (j, g), (iae, ovs) in zip(asks, evaluate_many(asks, tanks), strict=True):
            os_[j].tell(g, iae, ovs)
    return os_
