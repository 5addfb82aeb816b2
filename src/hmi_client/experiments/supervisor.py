"""The paper's safe-gain supervisor, pure: samples in, a reason to fall back (or none) out.

An episode whose tracking is too poor at the end of its timer (|e| above ``band_cm``), or whose
level leaves ``level_lo_cm .. level_hi_cm`` at any time, falls back to the safe gains; the
runner then holds the setpoint until the level has settled (:class:`Settling`), so that the next
episode starts from steady state.
"""

from __future__ import annotations

from hc900.sample import LevelSample
from hmi_client.experiments.schema import Supervisor


class EpisodeWatch:
    """One episode under the supervisor, at setpoint ``sp``."""

    def __init__(self, sup: Supervisor, sp: float) -> None:
        self.sup = sup
        self.sp = sp

    def observe(self, s: LevelSample) -> str | None:
        """Why to fall back at once after sample ``s`` (the level out of range), or None."""
        sup = self.sup
        if sup.enabled and not sup.level_lo_cm <= s.pv <= sup.level_hi_cm:
            return f"level {s.pv:.2f} cm outside {sup.level_lo_cm:g}..{sup.level_hi_cm:g}"
        return None

    def at_end(self, last: LevelSample) -> str | None:
        """Why to fall back when the timer ends on sample ``last`` (tracking too poor), or None."""
        sup = self.sup
        if sup.enabled and abs(self.sp - last.pv) > sup.band_cm:
            return f"|e| = {abs(self.sp - last.pv):.2f} cm > {sup.band_cm:g} cm at the end of the timer"
        return None


class Settling:
    """After a fallback: settled once |e| has stayed within ``settle_band_cm`` for
    ``settle_hold_s`` of samples ``dt`` apart."""

    def __init__(self, sup: Supervisor, dt: float) -> None:
        self.band = sup.settle_band_cm
        self.need = max(1, round(sup.settle_hold_s / dt))
        self.inside = 0

    def observe(self, s: LevelSample) -> bool:
        self.inside = self.inside + 1 if abs(s.sp - s.pv) <= self.band else 0
        return self.settled

    @property
    def settled(self) -> bool:
        return self.inside >= self.need
