"""Process data (the paper's D_process): append-only CSV files that a crash cannot corrupt.

A directory holds one ``process-<UTC start>.csv`` per recorder session, plus ``events.jsonl``
(episode starts and ends, setpoint changes, supervisor fallbacks). Each row is written with a
single ``write`` to a file opened for appending, then flushed; a reader takes only lines that
end in a newline, so a row torn by a crash is never read as data. Rows are keyed by the PLC's
own clock: ``plc_run`` (bumped when the PLC restarts) and ``scan`` (its scan counter).

Load with pandas::

    import pandas as pd, glob
    df = pd.concat(pd.read_csv(f) for f in sorted(glob.glob("data/process-*.csv")))
    # a torn last line, if any, has no newline: pandas reads it as NaNs; drop with df.dropna()

or, without pandas, ``hmi_client.data.read_rows(directory)``.
"""

from __future__ import annotations

import json
import os
import time
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

COLUMNS: tuple[str, ...] = (
    "wall_time", "plc_run", "scan", "plant_time_s", "episode", "sp", "pv", "out", "u_hat",
    "gain", "reset", "rate", "kp", "ki", "kd", "ktau", "auto", "flow_pv", "pump_pct",
    "valve_pct", "flow_gain", "fallbacks", "missed", "flags",
)  # fmt: skip
FLAG_GAP = "gap"  # level-loop samples were missed before this row (count in ``missed``)
FLAG_RESTART = "restart"  # the PLC restarted (scan counter went back) before this row
FLAG_RECONNECT = "reconnect"  # the connection was lost and regained before this row
FLAG_FALLBACK = "fallback"  # the safe gains were applied since the previous row


class Row(NamedTuple):
    """One recorded level-loop sample."""

    wall_time: float  # s since the epoch, when the HMI read it
    plc_run: int
    scan: int
    plant_time_s: float
    episode: int
    sp: float  # cm
    pv: float  # cm
    out: float  # %
    u_hat: float  # %
    gain: float
    reset: float  # repeats/min
    rate: float  # min
    kp: float
    ki: float  # 1/s
    kd: float  # s
    ktau: float
    auto: int
    flow_pv: float  # L/min
    pump_pct: float
    valve_pct: float
    flow_gain: float
    fallbacks: int
    missed: int
    flags: str

    @classmethod
    def parse(cls, fields: list[str]) -> Row:
        vals: list[Any] = []
        for value, column in zip(fields, COLUMNS, strict=True):
            kind = _KINDS[column]
            vals.append(value if kind is str else kind(value))
        return cls(*vals)

    def has(self, flag: str) -> bool:
        return flag in self.flags.split(";")


_KINDS: dict[str, type] = typing.get_type_hints(Row)  # float | int | str per column


def _fmt(v: object) -> str:
    return repr(v) if isinstance(v, float) else str(v)


class AppendOnlyCsv:
    """A CSV file appended one whole line per ``os.write``."""

    def __init__(
        self, path: Path, columns: tuple[str, ...] = COLUMNS, *, fsync_every_s: float = 1.0
    ) -> None:
        self.path = path
        self.columns = columns
        new = not path.exists()
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._fsync_every_s = fsync_every_s
        self._last_sync = time.monotonic()
        self.rows = 0
        if new:
            self._write(",".join(columns) + "\n")

    def _write(self, line: str) -> None:
        data = line.encode()
        n = os.write(self._fd, data)
        if n != len(data):  # a regular file takes the whole line; anything else is a disk problem
            raise OSError(f"short write to {self.path}: {n} of {len(data)} bytes")

    def append(self, values: Mapping[str, Any] | tuple[Any, ...]) -> None:
        vals = [values[c] for c in self.columns] if isinstance(values, Mapping) else list(values)
        if len(vals) != len(self.columns):
            raise ValueError(f"{len(vals)} values for {len(self.columns)} columns")
        self._write(",".join(_fmt(v) for v in vals) + "\n")
        self.rows += 1
        now = time.monotonic()
        if now - self._last_sync >= self._fsync_every_s:
            os.fsync(self._fd)
            self._last_sync = now

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1


def complete_lines(path: Path, offset: int = 0) -> tuple[list[str], int]:
    """Whole lines from byte ``offset`` on, and the offset after the last whole line."""
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read()
    end = data.rfind(b"\n")
    if end < 0:
        return [], offset
    return data[: end + 1].decode().splitlines(), offset + end + 1


@dataclass
class Cursor:
    """Where a reader of a data directory has got to (per file, in bytes)."""

    offsets: dict[str, int] = field(default_factory=dict)


def data_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("process-*.csv"))


def read_new_rows(directory: Path, cursor: Cursor | None = None) -> tuple[list[Row], Cursor]:
    """Rows added since ``cursor`` (all rows without one), oldest file first."""
    cursor = cursor or Cursor()
    rows: list[Row] = []
    for path in data_files(directory):
        offset = cursor.offsets.get(path.name, 0)
        lines, new_offset = complete_lines(path, offset)
        rows += _parse(lines)
        cursor.offsets[path.name] = new_offset
    return rows, cursor


def _parse(lines: list[str]) -> list[Row]:
    return [
        Row.parse(line.split(",")) for line in lines if line and not line.startswith("wall_time")
    ]


def read_rows(path: Path) -> list[Row]:
    """Every complete row of a data directory (its files oldest first) or of one process CSV."""
    if path.is_file():
        return _parse(complete_lines(path)[0])
    return read_new_rows(path)[0]


class EventLog:
    """``events.jsonl``: one JSON object a line, same append discipline as the CSV."""

    def __init__(self, directory: Path) -> None:
        self.path = directory / "events.jsonl"
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def emit(self, event: str, **fields: Any) -> None:
        line = json.dumps({"event": event, "wall_time": time.time(), **fields}) + "\n"
        os.write(self._fd, line.encode())
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def read_events(directory: Path) -> list[dict[str, Any]]:
    path = directory / "events.jsonl"
    if not path.exists():
        return []
    lines, _ = complete_lines(path)
    return [json.loads(line) for line in lines if line.strip()]
