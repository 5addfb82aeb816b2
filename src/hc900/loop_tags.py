"""One typed handle on a loop's tag names: ``LoopTags(1).gain == "loop1.gain"``.

A loop's tuning is three tags (Gain, Reset, Rate) that are read, written and converted together
(with ktau and Tf where the map has them);
every caller that needs them (the soft-PLC's scan, the HMI's client, CLI, dashboard, the lab)
builds and reads that triple here, so a renamed or added tuning tag is one edit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from hc900.tuning import HC900Tuning


@dataclass(frozen=True)
class LoopTags:
    """The tag names of loop ``n`` (1: level, 2: flow)."""

    n: int

    @classmethod
    def named(cls, prefix: str) -> LoopTags:
        """``LoopTags.named("loop2") == LoopTags(2)``."""
        head, _, num = prefix.partition("loop")
        if head or not num.isdigit():
            raise ValueError(f"{prefix!r} is not a loop (loop1, loop2, ...)")
        return cls(int(num))

    @property
    def prefix(self) -> str:
        return f"loop{self.n}"

    def __getitem__(self, field: str) -> str:
        """Any of the loop's tags by its field: ``LoopTags(1)["out_hi"] == "loop1.out_hi"``."""
        return f"{self.prefix}.{field}"

    @property
    def gain(self) -> str:
        return self["gain"]

    @property
    def reset(self) -> str:
        return self["reset"]

    @property
    def rate(self) -> str:
        return self["rate"]

    @property
    def tuning(self) -> tuple[str, str, str]:
        """Gain, Reset, Rate: the tags a tuning is written to."""
        return self.gain, self.reset, self.rate

    @property
    def law(self) -> tuple[str, str]:
        """ktau and Tf: the rest of a :class:`~hc900.tuning.Tuning`, on the soft-PLC's lab
        block (a real HC900 has neither tag)."""
        return self["ktau"], self["tf"]

    @property
    def safe_tuning(self) -> tuple[str, str, str]:
        """The safe Gain, Reset, Rate the loop falls back to (level loop)."""
        return self["safe_gain"], self["safe_reset"], self["safe_rate"]

    def tuning_values(self, hc: HC900Tuning) -> dict[str, float]:
        """``{loopN.gain: ..., loopN.reset: ..., loopN.rate: ...}`` for a write."""
        return dict(zip(self.tuning, (hc.gain, hc.reset, hc.rate), strict=True))

    def read_tuning(self, values: Mapping[str, float]) -> HC900Tuning:
        """The tuning in ``values`` (a read of at least ``tuning``)."""
        gain, reset, rate = (values[t] for t in self.tuning)
        return HC900Tuning(gain=gain, reset=reset, rate=rate)


LEVEL = LoopTags(1)
FLOW = LoopTags(2)
