"""The agent's gains history (``gains.csv`` beside its checkpoint): one row per episode answered.

The trainer writes it (whole file, atomically, after every episode); anyone reading it (the lab's
progress lines and summary, the tests) reads it here, with its types.
"""

from __future__ import annotations

import csv
import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

from hc900 import Tuning

HISTORY_FILE = "gains.csv"
GAINS_COLUMNS = (
    "episode", "kp", "ki", "kd", "ktau", "return", "iae", "written", "compute_s",
    "written_kp", "written_ki", "written_kd", "ms", "explored", "refused", "clipped", "fallback",
)  # fmt: skip


@dataclass
class EpisodeLog:
    """One episode's outcome: the actor's gains after learning from it (``kp, ki, kd, ktau``)
    and the tuning written for the next episode (``written_*``: the actor's, or an exploratory
    draw around them, after the bounds, the trust region and the stability check)."""

    episode: int
    kp: float
    ki: float
    kd: float
    ktau: float
    ret: float  # sum of rewards over the episode's transitions (unscaled)
    iae: float  # cm*s over the episode's samples
    written: bool
    compute_s: float
    written_kp: float = 0.0
    written_ki: float = 0.0
    written_kd: float = 0.0
    ms: float = 0.0  # Ms of the written tuning against the configured model
    explored: bool = False  # the written tuning is an exploratory draw
    refused: int = 0  # candidates the stability check refused before this one
    clipped: bool = False  # the proposal was clipped to the bounds or the trust region
    fallback: str = ""  # why the HMI fell back to safe gains in this episode, if it did

    @property
    def tuning(self) -> Tuning:
        """The actor's tuning after this episode."""
        return Tuning(kp=self.kp, ki=self.ki, kd=self.kd, ktau=self.ktau)

    @property
    def written_gains(self) -> Tuning:
        """The tuning written for the next episode (the actor's ktau with it)."""
        return Tuning(kp=self.written_kp, ki=self.written_ki, kd=self.written_kd, ktau=self.ktau)

    def csv_row(self) -> list[object]:
        row: dict[str, object] = {**dataclasses.asdict(self), "return": self.ret}
        row.update(compute_s=round(self.compute_s, 4), written=int(self.written),
                   explored=int(self.explored), clipped=int(self.clipped))  # fmt: skip
        return [row[c] for c in GAINS_COLUMNS]

    @classmethod
    def from_csv(cls, row: dict[str, str]) -> EpisodeLog:
        kinds = {f.name: f.type for f in dataclasses.fields(cls)}
        values: dict[str, object] = {}
        for name, kind in kinds.items():
            raw = row["return" if name == "ret" else name]
            if kind == "bool":
                values[name] = bool(int(raw))
            elif kind == "int":
                values[name] = int(float(raw))
            elif kind == "float":
                values[name] = float(raw)
            else:
                values[name] = raw
        return cls(**values)  # type: ignore[arg-type]


def write_history(path: Path, history: list[EpisodeLog]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(GAINS_COLUMNS)
        for h in history:
            w.writerow(h.csv_row())
    os.replace(tmp, path)  # a reader sees the old history or the new, never half of one


def read_history(path: Path) -> list[EpisodeLog]:
    """The history at ``path`` (empty if the agent has not written one yet)."""
    if not path.exists():
        return []
    with open(path, encoding="utf-8", newline="") as f:
        return [EpisodeLog.from_csv(r) for r in csv.DictReader(f)]
