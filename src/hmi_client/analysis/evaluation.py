"""Metrics of a recorded run: one StepMetrics per episode that was a step change."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict, field_validator

from hc900 import Tuning
from hmi_client.data import Row
from loopmath.metrics import MetricsError, StepMetrics, average, step_metrics


def episode_metrics(
    rows: Sequence[Row], *, dt: float = 1.0, band: float = 0.05, min_step: float = 0.5
) -> dict[int, StepMetrics]:
    """Metrics of each episode (episode id > 0) whose setpoint differs from the level at its
    start by at least ``min_step`` cm. Each response starts from the last sample before the
    episode, so that the step and the first output move (the proportional kick) are seen."""
    out: dict[int, StepMetrics] = {}
    for ep in sorted({r.episode for r in rows if r.episode > 0}):
        idx = [i for i, r in enumerate(rows) if r.episode == ep]
        if len(idx) < 3:
            continue
        before = rows[idx[0] - 1] if idx[0] > 0 else rows[idx[0]]
        first = rows[idx[0]]
        rs = [before.replace(sp=first.sp), *(rows[i] for i in idx)]
        if abs(rs[0].sp - rs[0].pv) < min_step:
            continue
        try:
            out[ep] = step_metrics(
                [r.pv for r in rs], [r.sp for r in rs], [r.out for r in rs], dt, band=band
            )
        except MetricsError:
            continue
    return out


def summarise(rows: Sequence[Row], **kw: float) -> dict[str, float]:
    """The average of each metric over the step changes of a run."""
    return average(list(episode_metrics(rows, **kw).values()))


class Metrics(BaseModel):
    """The paper's metrics of a response (NaN where one does not exist, e.g. never settled)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    iae: float  # of the error normalised by the step size, s
    ise: float  # of the normalised error squared, s
    tv: float  # total variation of the level, normalised by the step
    tv_u: float  # total variation of the output, normalised by the step
    os_pct: float  # overshoot, % of the step
    st_s: float  # settling time, s

    @field_validator("*", mode="before")
    @classmethod
    def _null_is_nan(cls, v: Any) -> Any:
        """A metric that does not exist: NaN here, null in strict JSON (results.json)."""
        return math.nan if v is None else v

    @classmethod
    def of(cls, values: Mapping[str, float]) -> Metrics:
        return cls(**{k: float(values[k]) for k in cls.model_fields})

    def as_dict(self) -> dict[str, float]:
        return self.model_dump()


class StepResult(Metrics):
    """One step change's metrics, and the step (cm)."""

    step: float


class Evaluation(BaseModel):
    """A tuning run through the paper's evaluation sequence under one condition."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    condition: str
    gains: Tuning | None  # None: the gains the PLC had
    steps: dict[int, StepResult]  # per episode that was a step change
    average: Metrics  # over the step changes
    data_file: str  # the run's process data
