"""What the pretrained agent's episodes add to its context: a model, and that model's robust best.

After each of its first episodes (``AgentConfig.pretrained_model_episodes``) the pretrained
agent identifies the loop's model from the setpoint steps it has run (``loopmath.identify``,
as the offline tuner does), searches the model for its robust best (``rl_agent.offline``'s
robust search: the mean IAE over nominal, valve at 50 % and flow Gain halved, under the
overshoot and load-step constraints, over the model and its dead-time twin), and proposes
whichever of that and the context tuner's answer the model predicts better, each as the
per-episode factor will let it be written (:func:`choose`). The rules a write passes (the
factor, the bounds, Ms) then apply to it as to any proposal.

One episode is one closed-loop setpoint step of 240 s from rest; ``loopmath.identify.fit``
wants two windows, so a single episode is read as its two halves (the second's state at its
start is the fit's to find, as any window's is).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from hc900 import Tuning
from loopmath import identify
from loopmath.identify import Fit, IdentificationError
from loopmath.oracle import penalised
from rl_agent import offline

F64 = npt.NDArray[np.float64]

MIN_R2 = offline.MIN_R2  # below this the output does not explain the PV: no model
MIN_SAMPLES = 60  # an episode shorter than this gives no window
# The model's robust best is searched at this Ms on the identified model: the limit the shipped
# model was pretrained with (the offline proposal starts higher, ``offline.ROBUST_TARGET_MS``).
MODEL_MS = 1.6


def windows(episodes: Sequence[tuple[F64, F64]]) -> list[tuple[F64, F64]]:
    """The identification windows of ``episodes`` (each (u in %, y in % of span) from the sample
    before its step): one each, or a single episode's two halves."""
    eps = [(np.asarray(u, dtype=np.float64), np.asarray(y, dtype=np.float64))
           for u, y in episodes if len(u) >= MIN_SAMPLES]  # fmt: skip
    if len(eps) == 1:
        u, y = eps[0]
        h = len(u) // 2
        return [(u[:h], y[:h]), (u[h:], y[h:])]
    return eps


def identified(episodes: Sequence[tuple[F64, F64]], dt: float) -> Fit | None:
    """The model from the episodes (None: too little data, or a fit that does not explain
    them, R2 below ``MIN_R2``)."""
    wins = windows(episodes)
    if len(wins) < 2:
        return None
    try:
        fit = identify.fit(wins, dt=dt)
    except IdentificationError:
        return None
    return fit if fit.r2 >= MIN_R2 else None


def model_proposal(fit: Fit, out_pct: float) -> Tuning:
    """The identified model's robust best (``offline.robust_search`` at Ms ``MODEL_MS``)."""
    return offline.robust_search(fit, out_pct, max_ms=MODEL_MS)


def predicted(g: Tuning, fit: Fit, out_pct: float, dt: float = 1.0) -> float:
    """The robust score the model predicts for ``g``: its merit plus the constraint penalty
    (``loopmath.oracle.penalised``), the mean over ``offline.robust_models``."""
    scores = offline.robust_scores(g, offline.robust_models(fit), out_pct, dt)
    return float(np.mean([penalised(sc.merit, sc.excess) for sc in scores]))


def choose(
    tuner: Tuning, fit: Fit | None, out_pct: float, limit: Callable[[Tuning], Tuning]
) -> tuple[Tuning, str, Tuning | None]:
    """The proposal after an episode: the context tuner's, or the model's robust best where
    the model predicts it better, each as ``limit`` (the per-episode factor and the bounds)
    will let it be written: a model's answer cut short in one gain and not another is not what
    the model predicted. Returns (gains, which: "tuner" | "model", the model's, limited)."""
    mine_tuner = limit(tuner)
    if fit is None:
        return mine_tuner, "tuner", None
    mine = limit(model_proposal(fit, out_pct))
    if predicted(mine, fit, out_pct) < predicted(mine_tuner, fit, out_pct):
        return mine, "model", mine
    return mine_tuner, "tuner", mine
