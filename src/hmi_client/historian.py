"""A plant's history, as the HMI records it or as a historian exports it, screened for what a
tuning may be learnt from.

Two ways in, one :class:`History` out (arrays at the loop's sample time, PV in its units):

- :func:`read_recorded`: a directory ``hmi-client record`` or ``hmi-client run`` wrote (its
  ``process-*.csv`` rows and ``events.jsonl``), read as it is;
- :func:`read_export`: a plain CSV a historian exports, through a column map
  (``time=Timestamp,pv=LIC101.PV,sp=LIC101.SP,out=LIC101.OP,mode=LIC101.MODE``, and ``kp``,
  ``ki``, ``kd`` or the HC900's ``gain``, ``reset``, ``rate`` where present), with its sample
  time and the PV's range stated.

:func:`screen` then finds what nothing may be learnt from, and says so: gaps (samples
missing), repeated stamps (dropped), the loop in manual, the output saturated at a limit, and
the recorder's own marks (a PLC restart, a lost connection, a fallback to the safe gains). What
is left is cut into :class:`Segment` s of constant tuning, each long enough to read a response
from. :func:`check_excitation` refuses data with too little in them to tune from, naming what
is missing (:class:`HistoryRefused`). Pure functions past the readers.
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt

from hc900 import HC900Tuning, Tuning
from hmi_client import data

F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

COLUMN_KEYS = ("time", "pv", "sp", "out", "mode", "kp", "ki", "kd", "gain", "reset", "rate")
REQUIRED = ("time", "pv", "sp", "out")
AUTO_WORDS = frozenset({"1", "auto", "a", "automatic", "cas", "cascade", "true", "on"})
SATURATION_PCT = 0.5  # an output within this of 0 % or 100 % is at its limit
MIN_SEGMENT_S = 600.0  # a usable stretch shorter than this is not read
GAP_FACTOR = 1.5  # a stamp further than this many sample times from the last is a gap
MOVE_PCT = 0.5  # a setpoint change of at least this % of the span is a move
UPSET_PCT = 1.0  # a PV this % of the span off a steady setpoint for UPSET_S is an upset
UPSET_S = 30.0
TRACKING_PCT = 5.0  # a closed loop holds its PV within this % of span of SP (median)


class HistoryError(ValueError):
    """A history that cannot be read: a missing column, a bad stamp or value (named)."""


class HistoryRefused(ValueError):
    """A history read, but with too little in it to tune from; ``reasons`` name what is missing."""

    def __init__(self, reasons: list[str]) -> None:
        super().__init__("; ".join(reasons))
        self.reasons = reasons


@dataclass(frozen=True)
class History:
    """One loop's history at its sample time ``dt_s``: ``t_s`` plant seconds from the first
    sample; PV and SP in PV units over ``span`` (lo, hi); the output in %; ``auto`` the loop's
    mode; the gains in force (kp %/%, ki 1/s, kd s; NaN where the source has none); ``cut`` a
    sample after which the record does not continue (a restart, a lost connection, a fallback,
    a gap), ``repeated`` the rows dropped for a repeated stamp; ``episode`` the HMI's episode id
    of each sample, where the source is the HMI's own recording (None otherwise)."""

    t_s: F64
    pv: F64
    sp: F64
    out: F64
    auto: B
    kp: F64
    ki: F64
    kd: F64
    ktau: F64
    cut: B
    dt_s: float
    span: tuple[float, float]
    source: str
    repeated: int = 0
    notes: tuple[str, ...] = ()
    episode: npt.NDArray[np.int64] | None = None

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def width(self) -> float:
        return self.span[1] - self.span[0]

    def pct(self, x: F64) -> F64:
        """PV units as % of the span."""
        return (x - self.span[0]) * 100.0 / self.width


@dataclass(frozen=True)
class Segment:
    """A usable stretch ``[start, stop)`` of samples, under one tuning (NaN: unknown)."""

    start: int
    stop: int
    kp: float
    ki: float
    kd: float

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass
class Screened:
    """What :func:`screen` found: the usable segments and, for the rest, why not (plant s per
    reason)."""

    history: History
    segments: list[Segment]
    excluded_s: dict[str, float] = field(default_factory=dict)
    moves: int = 0  # setpoint moves within the usable segments
    upsets: int = 0  # PV upsets at a steady setpoint within them

    @property
    def total_s(self) -> float:
        return len(self.history) * self.history.dt_s

    @property
    def used_s(self) -> float:
        return sum(len(s) for s in self.segments) * self.history.dt_s

    def report(self) -> dict[str, object]:
        h = self.history
        return {
            "source": h.source,
            "samples": len(h),
            "sample_s": h.dt_s,
            "hours": round(self.total_s / 3600.0, 3),
            "used_hours": round(self.used_s / 3600.0, 3),
            "used_fraction": round(self.used_s / max(self.total_s, 1e-9), 4),
            "segments": len(self.segments),
            "tunings": len({(s.kp, s.ki, s.kd) for s in self.segments}),
            "setpoint_moves": self.moves,
            "upsets": self.upsets,
            "not_used_s": {k: round(v, 1) for k, v in sorted(self.excluded_s.items())},
            "repeated_stamps_dropped": h.repeated,
            "notes": list(h.notes),
        }


# ----- reading --------------------------------------------------------------------------------
def read_recorded(directory: Path, *, span: tuple[float, float] | None = None) -> History:
    """A directory the HMI recorded: its rows (``hmi_client.data``) and events. The PV's span
    is the one the run logged (``experiment_start``), else ``span``, else 0..100 (noted)."""
    if not directory.is_dir():
        raise HistoryError(f"{directory}: no such directory")
    if not data.data_files(directory):
        raise HistoryError(f"{directory}: no process-*.csv (not an HMI recording)")
    try:
        rows = data.read_rows(directory)
    except (ValueError, KeyError) as e:
        raise HistoryError(f"{directory}: {e}") from e
    if not rows:
        raise HistoryError(f"{directory}: no complete rows")
    notes: list[str] = []
    logged: list[list[float]] = [
        e["pv_span"] for e in data.read_events(directory) if isinstance(e.get("pv_span"), list)
    ]
    if span is None and logged:
        span = (float(logged[-1][0]), float(logged[-1][1]))
    if span is None:
        span = (0.0, 100.0)
        notes.append("the PV's span was not logged: 0..100 assumed (give --pv-range)")
    t = np.array([r.plant_time_s for r in rows], dtype=np.float64)
    run = np.array([r.plc_run for r in rows])
    # repeated stamps (a row recorded twice): dropped
    keep = np.ones(len(rows), dtype=bool)
    keep[1:] = ~((np.diff(t) == 0) & (run[1:] == run[:-1]))
    repeated = int((~keep).sum())
    rows = [r for r, k in zip(rows, keep, strict=True) if k]
    t = t[keep]
    dts = np.diff(t)
    dt = float(np.median(dts[dts > 0])) if np.any(dts > 0) else 1.0
    broken = {data.FLAG_GAP, data.FLAG_RESTART, data.FLAG_RECONNECT, data.FLAG_FALLBACK}
    cut = np.zeros(len(rows), dtype=bool)  # True: the record breaks before this sample
    for i, r in enumerate(rows):
        if i and (broken & set(r.flags.split(";")) or r.plc_run != rows[i - 1].plc_run):
            cut[i] = True
    if len(t) > 1:
        cut[1:] |= np.diff(t) > GAP_FACTOR * dt

    def col(name: str) -> F64:
        return np.array([getattr(r, name) for r in rows], dtype=np.float64)

    return History(
        t_s=t - t[0], pv=col("pv"), sp=col("sp"), out=col("out"),
        auto=col("auto") > 0.5, kp=col("kp"), ki=col("ki"), kd=col("kd"), ktau=col("ktau"),
        cut=cut, dt_s=dt, span=span, source=str(directory), repeated=repeated, notes=tuple(notes),
        episode=np.array([r.episode for r in rows], dtype=np.int64),
    )  # fmt: skip


def parse_columns(text: str) -> dict[str, str]:
    """``time=Timestamp,pv=LIC101.PV,...`` as {key: column}; HistoryError naming a bad key."""
    out: dict[str, str] = {}
    for item in (x for x in text.split(",") if x.strip()):
        key, eq, col = item.partition("=")
        key = key.strip()
        if not eq or not col.strip():
            raise HistoryError(f"--columns: {item!r} is not KEY=COLUMN")
        if key not in COLUMN_KEYS:
            raise HistoryError(f"--columns: unknown key {key!r}; keys: {', '.join(COLUMN_KEYS)}")
        out[key] = col.strip()
    missing = [k for k in REQUIRED if k not in out]
    if missing:
        raise HistoryError(f"--columns: no {', '.join(missing)} (needs {', '.join(REQUIRED)})")
    if any(k in out for k in ("gain", "reset", "rate")) and any(k in out for k in ("kp", "ki", "kd")):
        raise HistoryError("--columns: the gains as kp,ki,kd or as gain,reset,rate, not both")
    return out


def _stamp(text: str, unit: str, where: str) -> float:
    if unit == "iso":
        try:
            return datetime.fromisoformat(text.strip().replace("Z", "+00:00")).timestamp()
        except ValueError:
            raise HistoryError(f"{where}: {text!r} is not an ISO 8601 time") from None
    try:
        return float(text) * {"s": 1.0, "ms": 1e-3, "min": 60.0}[unit]
    except ValueError:
        raise HistoryError(f"{where}: {text!r} is not a number of {unit}") from None


def read_export(
    path: Path,
    columns: dict[str, str],
    *,
    sample_s: float,
    span: tuple[float, float],
    time_unit: str = "iso",
    out_span: tuple[float, float] = (0.0, 100.0),
) -> History:
    """A historian's CSV export: a header row, then one row per sample. ``columns`` maps our
    keys to its column names (:func:`parse_columns`); ``sample_s`` is its stated sample time,
    ``span`` the PV's range (PV units), ``time_unit`` how its stamps read (``iso``, or a number
    of ``s``, ``ms``, ``min``), ``out_span`` the output's range (% by default). Rows with an
    empty or non-numeric value in a column are refused, naming the line and the column."""
    if not sample_s > 0:
        raise HistoryError(f"--sample-s must be > 0, not {sample_s:g}")
    if not span[1] > span[0]:
        raise HistoryError(f"--pv-range {span[0]:g},{span[1]:g}: the low end must be below the high end")
    if time_unit not in ("iso", "s", "ms", "min"):
        raise HistoryError(f"--time-unit {time_unit!r}: iso, s, ms or min")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            absent = [c for c in columns.values() if c not in header]
            if absent:
                raise HistoryError(f"{path}: no column {', '.join(repr(c) for c in absent)} "
                                   f"(columns: {', '.join(header[:12])})")  # fmt: skip
            raw = list(reader)
    except OSError as e:
        raise HistoryError(f"{path}: cannot read: {e.strerror}") from e
    except UnicodeDecodeError as e:
        raise HistoryError(f"{path}: not a text CSV ({e.reason})") from e
    if not raw:
        raise HistoryError(f"{path}: no rows after the header")
    values: dict[str, list[float]] = {k: [] for k in columns}
    for n, row in enumerate(raw, start=2):
        for key, col in columns.items():
            text = row.get(col) or ""
            where = f"{path.name}: line {n}: {col}"
            if key == "time":
                values[key].append(_stamp(text, time_unit, where))
            elif key == "mode":
                values[key].append(1.0 if text.strip().lower() in AUTO_WORDS else 0.0)
            else:
                try:
                    v = float(text)
                except ValueError:
                    raise HistoryError(f"{where}: {text!r} is not a number") from None
                if not math.isfinite(v):
                    raise HistoryError(f"{where}: {text!r} is not a finite number")
                values[key].append(v)
    t = np.array(values["time"])
    order = np.argsort(t, kind="stable")
    arr = {k: np.array(v)[order] for k, v in values.items()}
    t = arr["time"]
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = np.diff(t) > 0
    repeated = int((~keep).sum())
    arr = {k: v[keep] for k, v in arr.items()}
    t = arr["time"]
    n = len(t)
    nan = np.full(n, np.nan)
    kp, ki, kd = arr.get("kp", nan), arr.get("ki", nan), arr.get("kd", nan)
    if "gain" in arr:
        g = [Tuning.from_hc900(HC900Tuning(gain=a, reset=b, rate=c)) for a, b, c in zip(
            arr["gain"], arr.get("reset", np.zeros(n)), arr.get("rate", np.zeros(n)), strict=True)]  # fmt: skip
        kp, ki, kd = (np.array([getattr(x, k) for x in g]) for k in ("kp", "ki", "kd"))
    lo, hi = out_span
    out = (arr["out"] - lo) * 100.0 / (hi - lo)
    cut = np.zeros(n, dtype=bool)
    cut[1:] = np.diff(t) > GAP_FACTOR * sample_s
    notes = [] if "mode" in arr else ["no mode column: the loop taken as in automatic throughout"]
    if "kp" not in arr and "gain" not in arr:
        notes.append("no gains in the export: the tuning in force is unknown")
    return History(
        t_s=t - t[0], pv=arr["pv"], sp=arr["sp"], out=out,
        auto=arr["mode"] > 0.5 if "mode" in arr else np.ones(n, dtype=bool),
        kp=kp, ki=ki, kd=kd, ktau=nan, cut=cut, dt_s=sample_s, span=span, source=str(path),
        repeated=repeated, notes=tuple(notes),
    )  # fmt: skip


# ----- screening ------------------------------------------------------------------------------
def _runs(mask: B) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in ``mask``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def screen(h: History, *, min_segment_s: float = MIN_SEGMENT_S) -> Screened:
    """The usable segments of ``h`` and why the rest is not used: the loop in manual, the
    output saturated at a limit (and the minute after, while the loop winds back), samples
    next to a break in the record (gaps, restarts, lost connections, fallbacks: the minute
    after), stretches too short to read, and unknown gains that change mid-record."""
    n = len(h)
    dt = h.dt_s
    why: dict[str, float] = {}
    manual = ~h.auto
    sat = (h.out <= SATURATION_PCT) | (h.out >= 100.0 - SATURATION_PCT)
    after = max(1, round(60.0 / dt))
    sat_wide = sat.copy()
    for a, b in _runs(sat):
        sat_wide[a : min(n, b + after)] = True
    broken = np.zeros(n, dtype=bool)
    for i in np.flatnonzero(h.cut):
        broken[i : min(n, i + after)] = True
    bad_gain = np.isfinite(h.kp) & (h.kp <= 0)
    ok = np.ones(n, dtype=bool)
    for reason, mask in (("manual", manual), ("output saturated", sat_wide & ~manual),
                         ("after a gap, restart or fallback", broken & ~manual & ~sat_wide),
                         ("gains not valid", bad_gain)):  # fmt: skip
        hit = mask & ok
        if hit.any():
            why[reason] = why.get(reason, 0.0) + float(hit.sum()) * dt
        ok &= ~mask
    segments: list[Segment] = []
    min_len = max(2, round(min_segment_s / dt))
    for a, b in _runs(ok):
        # a break in the record splits a run; so does a change of tuning
        edges = [a, *(i for i in range(a + 1, b) if h.cut[i] or _retuned(h, i)), b]
        for s, e in itertools.pairwise(edges):
            if e - s < min_len:
                why["stretch too short"] = why.get("stretch too short", 0.0) + (e - s) * dt
                continue
            segments.append(Segment(s, e, float(h.kp[s]), float(h.ki[s]), float(h.kd[s])))
    scr = Screened(h, segments, why)
    scr.moves, scr.upsets = _events(h, segments)
    return scr


def _retuned(h: History, i: int) -> bool:
    a = (h.kp[i - 1], h.ki[i - 1], h.kd[i - 1])
    b = (h.kp[i], h.ki[i], h.kd[i])
    return any(math.isfinite(x) and math.isfinite(y) and abs(x - y) > 1e-6 * max(abs(x), 1e-9)
               for x, y in zip(a, b, strict=True))  # fmt: skip


def _events(h: History, segments: list[Segment]) -> tuple[int, int]:
    """Setpoint moves and PV upsets (off a steady setpoint) within the segments."""
    moves = upsets = 0
    hold = max(1, round(UPSET_S / h.dt_s))
    for s in segments:
        sp = h.pct(h.sp[s.start : s.stop])
        pv = h.pct(h.pv[s.start : s.stop])
        step = np.abs(np.diff(sp)) >= MOVE_PCT
        moves += int(step.sum())
        steady = np.ones(len(sp), dtype=bool)
        for i in np.flatnonzero(step):  # a move's own response is not an upset
            steady[i : i + 20 * hold] = False
        off = (np.abs(sp - pv) >= UPSET_PCT) & steady
        upsets += sum(1 for a, b in _runs(off) if b - a >= hold)
    return moves, upsets


def check_excitation(scr: Screened) -> None:
    """Refuse (:class:`HistoryRefused`) a history with nothing to tune from, naming what is
    missing: no usable data at all (the loop in manual throughout, or every stretch saturated
    or broken), no setpoint moves and no upsets, or data that are not a closed level loop
    (its PV does not follow its setpoint)."""
    h = scr.history
    reasons: list[str] = []
    hours = scr.total_s / 3600.0
    if not scr.segments:
        if h.auto.size and not h.auto.any():
            reasons.append(f"the loop is in manual throughout ({hours:.2f} h): no closed-loop data")
        else:
            top = sorted(scr.excluded_s.items(), key=lambda kv: -kv[1])
            said = ", ".join(f"{k} {v / 3600.0:.2f} h" for k, v in top) or "none"
            reasons.append(f"no usable stretch of {MIN_SEGMENT_S:g} s or more in {hours:.2f} h "
                           f"(not used: {said})")  # fmt: skip
        raise HistoryRefused(reasons)
    idx = np.concatenate([np.arange(s.start, s.stop) for s in scr.segments])
    err = np.abs(h.pct(h.sp[idx]) - h.pct(h.pv[idx]))
    if float(np.median(err)) > TRACKING_PCT:
        reasons.append(
            f"not a closed level loop: the PV does not follow the setpoint (median |SP - PV| "
            f"{float(np.median(err)):.1f} % of the span over the {scr.used_s / 3600.0:.2f} h used)"
        )
    if scr.moves == 0 and scr.upsets == 0:
        reasons.append(
            f"too little excitation: no setpoint changes (of {MOVE_PCT:g} % of the span or "
            f"more) and no disturbances (the PV {UPSET_PCT:g} % of the span off a steady "
            f"setpoint for {UPSET_S:g} s) in the {scr.used_s / 3600.0:.2f} h used"
        )
    if reasons:
        raise HistoryRefused(reasons)
