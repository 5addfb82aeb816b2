"""A terminal progress display for long runs (rich), quiet when output is not a terminal."""

from __future__ import annotations

import sys
from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from hmi_client.experiments import Progress as RunProgress


class ProgressDisplay:
    def __init__(self, title: str, *, enabled: bool = True) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[detail]}"),
            TimeElapsedColumn(),
            console=Console(stderr=True),
            disable=not self.enabled,
        )
        self._task = self._progress.add_task(title, total=None, detail="")

    def update(self, p: RunProgress) -> None:
        sp = f"SP {p.setpoint:g} cm" if p.setpoint is not None else "output step"
        detail = f"episode {p.episode} | {p.phase} | {sp} | {p.plant_s_left:5.0f} s left | IAE {p.iae:7.1f}"
        self._progress.update(
            self._task, total=p.total, completed=max(0, p.episode - 1), detail=detail
        )

    def __enter__(self) -> ProgressDisplay:
        self._progress.start()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._progress.stop()
