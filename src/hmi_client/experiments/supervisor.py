"""The paper's safe-gain supervisor, pure: samples in, a reason to fall back (or none) out.

An episode whose tracking is too poor at the end of its timer (|e| above ``band_cm``), or whose
level leaves ``level_lo_cm .. level_hi_cm`` at any time, falls back to the safe gains; the
runner then holds the setpoint until the level has settled (:class:`Settling`), so that the next
episode starts from steady state. Both take a supervisor whose limits are all given
(``Supervisor.for_span``: the runner's, for the PLC's level span).
"""

from __future__ import annotations

import math

from hc900.sample import LevelSample
from hmi_client.experiments.schema import Supervisor


class EpisodeWatch:
    """One episode under the supervisor, at setpoint ``sp``."""

    def __init__(self, sup: Supervisor, sp: float) -> None:
        limits = (sup.band_cm, sup.level_lo_cm, sup.level_hi_cm)
        if sup.enabled and None in limits:
            raise ValueError("the supervisor's limits are not all given: Supervisor.for_span")
        self.sup = sup
        band, lo, hi = (v if v is not None else math.nan for v in limits)
        self.band_cm, self.lo_cm, self.hi_cm = band, lo, hi
        self.sp = sp

    def observe(self, s: LevelSample) -> str | None:
        """Why to fall back at once after sample ``s`` (the level out of range), or None."""
        if self.sup.enabled and not self.lo_cm <= s.pv <= self.hi_cm:
            return f"level {s.pv:.2f} cm outside {self.lo_cm:g}..{self.hi_cm:g}"
        return None

    def at_end(self, last: LevelSample) -> str | None:
        """Why to fall back when the timer ends on sample ``last`` (tracking too poor), or None."""
        if self.sup.enabled and abs(self.sp - last.pv) > self.band_cm:
            return f"|e| = {abs(self.sp - last.pv):.2f} cm > {self.band_cm:g} cm at the end of the timer"
        return None


class Settling:
    """After a fallback: settled once |e| has stayed within ``settle_band_cm`` for
    ``settle_hold_s`` of samples ``dt`` apart."""

    def __init__(self, sup: Supervisor, dt: float) -> None:
        if sup.settle_band_cm is None:
            raise ValueError("the supervisor's settle band is not given: Supervisor.for_span")
        self.band = sup.settle_band_cm
        self.need = max(1, round(sup.settle_hold_s / dt))
        self.inside = 0

    def observe(self, s: LevelSample) -> bool:
        self.inside = self.inside + 1 if abs(s.sp - s.pv) <= self.band else 0
        return self.settled

    @property
    def settled(self) -> bool:
        return self.inside >= self.need
