"""Process data (the paper's D_process): append-only CSV files that a crash cannot corrupt.

A directory holds one ``process-<UTC start>.csv`` per recorder session, plus ``events.jsonl``
(episode starts and ends, setpoint changes, supervisor fallbacks). Each row is written with a
single ``write`` to a file opened for appending, then flushed; a reader takes only lines that
end in a newline, so a row torn by a crash is never read as data. Rows are keyed by the PLC's
own clock: ``plc_run`` (bumped when the PLC restarts) and ``scan`` (its scan counter). The
columns are :class:`Row`'s fields: the PLC's latched sample (``hc900.sample``, ``scan`` first),
then what the recorder adds (``wall_time`` ... ``flags``). Files are read by their header, so
files written with another column order read the same.

Load with pandas::

    import pandas as pd, glob
    df = pd.concat(pd.read_csv(f) for f in sorted(glob.glob("data/process-*.csv")))
    # a torn last line, if any, has no newline: pandas reads it as NaNs; drop with df.dropna()

or, without pandas, ``hmi_client.data.read_rows(directory)``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hc900 import HC900Tuning, Tuning, sample
from hc900.sample import LevelSample

EVENTS = "events.jsonl"  # an experiment run's events, beside its process data
FLAG_GAP = "gap"  # level-loop samples were missed before this row (count in ``missed``)
FLAG_RESTART = "restart"  # the PLC restarted (scan counter went back) before this row
FLAG_RECONNECT = "reconnect"  # the connection was lost and regained before this row
FLAG_FALLBACK = "fallback"  # the safe gains were applied since the previous row


@dataclass(frozen=True, slots=True)
class Row(LevelSample):
    """One recorded level-loop sample: the PLC's latched sample (``hc900.sample``), then what
    the recorder adds. Its fields, in order, are the CSV's columns."""

    wall_time: float  # s since the epoch, when the HMI read it
    plc_run: int  # bumped when the PLC restarts
    plant_time_s: float  # scan * scan period
    kp: float  # the sample's Gain/Reset/Rate in the paper's parallel form
    ki: float  # 1/s
    kd: float  # s
    missed: int  # samples missed just before this one
    flags: str  # ";"-joined FLAG_* values

    @classmethod
    def recorded(
        cls, latched: LevelSample, *, wall_time: float, plc_run: int, scan_s: float,
        missed: int = 0, flags: str = "",
    ) -> Row:  # fmt: skip
        """The row the recorder writes for a latched sample (its gains also in kp, ki, kd)."""
        g = Tuning.from_hc900(HC900Tuning(gain=latched.gain, reset=latched.reset, rate=latched.rate))
        return cls(
            **{f.name: getattr(latched, f.name) for f in sample.FIELDS},
            wall_time=wall_time, plc_run=plc_run, plant_time_s=round(latched.scan * scan_s, 6),
            kp=g.kp, ki=g.ki, kd=g.kd, missed=missed, flags=flags,
        )  # fmt: skip

    @classmethod
    def parse(cls, fields: list[str], columns: tuple[str, ...] | None = None) -> Row:
        """A row from its CSV fields, in ``columns`` order (a file's header; default ours)."""
        if columns is None or columns == COLUMNS:
            return cls(*(_KINDS[c](v) for c, v in zip(COLUMNS, fields, strict=True)))
        values = dict(zip(columns, fields, strict=True))
        return cls(**{c: _KINDS[c](values[c]) if c in values else _ABSENT[c] for c in COLUMNS})

    def values(self) -> tuple[Any, ...]:
        """The row's fields in column order."""
        return tuple(getattr(self, c) for c in COLUMNS)

    def replace(self, **fields: Any) -> Row:
        return dataclasses.replace(self, **fields)

    def has(self, flag: str) -> bool:
        return flag in self.flags.split(";")


COLUMNS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Row))
_KINDS: dict[str, type] = typing.get_type_hints(Row)  # float | int | str per column
KEY_COLUMNS = ("scan", "pv", "sp", "out", "u_hat", "gain", "reset", "rate", "episode", "plc_run")
_ABSENT: dict[str, Any] = {c: {float: math.nan, int: 0, str: ""}[k] for c, k in _KINDS.items()}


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

    def append(self, values: Row | Mapping[str, Any] | tuple[Any, ...]) -> None:
        if isinstance(values, Row):
            values = values.values()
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
    """Where a reader of a data directory has got to (per file: bytes read, its header)."""

    offsets: dict[str, int] = field(default_factory=dict)
    columns: dict[str, tuple[str, ...]] = field(default_factory=dict)


def data_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("process-*.csv"))


def run_files(directory: Path) -> list[Path]:
    """What an experiment run records in ``directory`` (process data and its events): a new run
    there would be read together with these."""
    events = directory / EVENTS
    return [*data_files(directory), *([events] if events.exists() else [])]


def read_new_rows(directory: Path, cursor: Cursor | None = None) -> tuple[list[Row], Cursor]:
    """Rows added since ``cursor`` (all rows without one), oldest file first."""
    cursor = cursor or Cursor()
    rows: list[Row] = []
    for path in data_files(directory):
        offset = cursor.offsets.get(path.name, 0)
        lines, new_offset = complete_lines(path, offset)
        if offset == 0 and lines:
            cursor.columns[path.name] = _header(path, lines.pop(0))
        elif path.name not in cursor.columns:  # a cursor saved with offsets only
            with open(path, encoding="utf-8") as f:
                cursor.columns[path.name] = _header(path, f.readline().rstrip("\n"))
        rows += _parse(lines, cursor.columns.get(path.name, COLUMNS))
        cursor.offsets[path.name] = new_offset
    return rows, cursor


def _header(path: Path, line: str) -> tuple[str, ...]:
    """A file's columns, by name: files written before a column moved still read, and so do
    files written before a column was added (it reads as NaN, 0 or ''); a file without the
    sample's key columns is not process data."""
    columns = tuple(line.split(","))
    missing = set(KEY_COLUMNS) - set(columns)
    if missing:
        raise ValueError(
            f"{path}: not a process-data file (no column {', '.join(sorted(missing))})"
        )
    return columns


def _parse(lines: list[str], columns: tuple[str, ...]) -> list[Row]:
    return [Row.parse(line.split(","), columns) for line in lines if line]


def last_row(directory: Path) -> Row | None:
    """The last complete row recorded in ``directory`` (its newest file that has one)."""
    for path in reversed(data_files(directory)):
        with open(path, "rb") as f:
            header = f.readline().decode("utf-8").rstrip("\n")
            start = f.tell()
            size = f.seek(0, os.SEEK_END)
            f.seek(max(start, size - 16384))
            partial_first = f.tell() > start
            lines = f.read().decode("utf-8", errors="replace").split("\n")[:-1]  # whole lines
        if partial_first:
            lines = lines[1:]
        lines = [line for line in lines if line]
        if lines:
            return Row.parse(lines[-1].split(","), _header(path, header))
    return None


def read_rows(path: Path) -> list[Row]:
    """Every complete row of a data directory (its files oldest first) or of one process CSV."""
    if path.is_file():
        lines = complete_lines(path)[0]
        return _parse(lines[1:], _header(path, lines[0])) if lines else []
    return read_new_rows(path)[0]


class EventLog:
    """``events.jsonl``: one JSON object a line, same append discipline as the CSV."""

    def __init__(self, directory: Path) -> None:
        self.path = directory / EVENTS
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
