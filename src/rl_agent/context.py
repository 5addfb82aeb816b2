"""What the pretrained agent sees of one training episode: a fixed-length context vector.

The same function serves the two places an episode comes from: the HMI's recorded rows on the
real path (:func:`of_rows`: the trainer, through the files the HMI writes), and the batched
simulator during pretraining (:func:`of_samples`). Nothing in it is the tank's model: it is the
closed loop's response to the episode's setpoint step under the gains in force, as any operator
station records it.

All in the PID's own units, so that tanks of any span read alike: the error as a fraction of
the step, ``(sp - pv) / (sp - sp_before)``, at the first ``FINE`` samples one by one (the dead
time and the first rise) and then as means over ``WINDOW``-sample windows to ``HOLD``; the
output's move from where it stood before the step per % of setpoint step (asinh-compressed: a
strong loop moves it by tens of % per %), at the same points; the gains in force as
``log kp``, ``log ki``, ``log(1 + kd)``; the output before the step as a fraction (the room to
move); and the step's sign (the plant is not symmetric: the outflow goes as the root of the
level).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from hc900 import Tuning
from hmi_client.data import Row

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]

HOLD = 240  # samples of an episode read (the HMI's training hold, 240 s at 1 s)
FINE = 20  # the first samples, one by one
WINDOW = 10  # then means over this many
POINTS = FINE + (HOLD - FINE) // WINDOW  # 42 per signal
GAINS = slice(2 * POINTS, 2 * POINTS + 3)  # where log kp, log ki, log(1 + kd) sit
DIM = 2 * POINTS + 5
KI_FLOOR = 1e-7  # 1/s: log ki of a loop without integral action


def log_gains(g: Tuning) -> tuple[float, float, float]:
    """The gains in the coordinates the agent reasons in: log kp, log ki, log(1 + kd)."""
    return math.log(g.kp), math.log(max(g.ki, KI_FLOOR)), math.log1p(g.kd)


def from_log(x: Sequence[float]) -> Tuning:
    """The inverse of :func:`log_gains`."""
    return Tuning(kp=math.exp(x[0]), ki=math.exp(x[1]), kd=max(math.expm1(x[2]), 0.0))


def _points(a: F64) -> F64:
    return np.concatenate([a[:FINE], a[FINE:HOLD].reshape(-1, WINDOW).mean(axis=1)])


def of_samples(
    pv: F64,
    out: F64,
    *,
    sp: float,
    sp_before: float,
    out_before: float,
    gains: Tuning,
    span: float,
) -> F32:
    """The context of one episode: ``pv`` and ``out`` its samples after the step (cm, %),
    ``sp`` its setpoint, ``sp_before`` the one before, ``out_before`` the output at the sample
    before the step, ``gains`` those in force, ``span`` the level's (cm). An episode shorter
    than ``HOLD`` samples is padded with its last; a longer one is read to ``HOLD``."""
    step = sp - sp_before
    if abs(step) < 1e-9 * max(span, 1.0):
        raise ValueError("the episode has no setpoint step: nothing to read its response from")
    if len(pv) == 0 or len(pv) != len(out):
        raise ValueError(f"pv and out: one sample each at least, and as many ({len(pv)}, {len(out)})")
    pv = np.asarray(pv, dtype=np.float64)[:HOLD]
    out = np.asarray(out, dtype=np.float64)[:HOLD]
    if len(pv) < HOLD:
        pv = np.concatenate([pv, np.full(HOLD - len(pv), pv[-1])])
        out = np.concatenate([out, np.full(HOLD - len(out), out[-1])])
    e = np.clip((sp - pv) / step, -3.0, 3.0)
    du = np.arcsinh((out - out_before) / (step * 100.0 / span))
    v = np.concatenate(
        [_points(e), _points(du), log_gains(gains), [out_before / 100.0, math.copysign(1.0, step)]]
    )
    return v.astype(np.float32)


def of_rows(rows: Sequence[Row], episode: int, *, span: float) -> F32:
    """The context of ``episode`` from the HMI's recorded rows, which
    must hold the sample before its first (the episode's lead) and its own samples; the gains
    in force are those its first sample carries, as the PLC held them."""
    idx = [i for i, r in enumerate(rows) if r.episode == episode]
    if not idx:
        raise ValueError(f"no recorded samples of episode {episode}")
    if idx[0] == 0:
        raise ValueError(f"episode {episode}: the sample before its step is not in the rows")
    before, first = rows[idx[0] - 1], rows[idx[0]]
    mine = [rows[i] for i in idx]
    return of_samples(
        np.array([r.pv for r in mine]), np.array([r.out for r in mine]), sp=first.sp,
        sp_before=before.sp, out_before=before.out,
        gains=Tuning(kp=first.kp, ki=first.ki, kd=first.kd), span=span,
    )  # fmt: skip
