"""A recorded step test's rows as the open-loop steps :mod:`loopmath.fopdt` fits."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hmi_client.data import Row
from loopmath.fopdt import StepData


def steps_from_rows(rows: Sequence[Row]) -> list[StepData]:
    """Each output step of a recorded step test (episodes > 0), from the sample before it to
    the next step."""
    steps = []
    for ep in sorted({r.episode for r in rows if r.episode > 0}):
        idx = [i for i, r in enumerate(rows) if r.episode == ep]
        if idx[0] == 0 or len(idx) < 2:
            continue
        before = rows[idx[0] - 1]
        du = rows[idx[0]].out - before.out
        if abs(du) < 1e-9:
            continue
        rs = [rows[i] for i in idx]
        dt = rs[1].plant_time_s - rs[0].plant_time_s
        t = np.arange(1, len(rs) + 1, dtype=np.float64) * dt
        steps.append(StepData(t, np.asarray([r.pv for r in rs], dtype=np.float64), du, before.pv))
    return steps
