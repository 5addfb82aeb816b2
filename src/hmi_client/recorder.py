"""The recorder: polls the PLC's latched level-loop sample and appends it to process data.

Every row is one level-loop sample, keyed by the PLC's scan counter, so poll jitter neither
duplicates nor misplaces samples. The poll rate defaults to twice the sample rate the PLC
reports (speed / level sample time), so at any speed the PLC can keep up with, every sample is
captured; what is missed anyway is recorded (``missed`` count and ``gap`` flag). When the PLC
goes away the recorder notes it, retries with backoff, and resumes by itself; a PLC restart
(scan counter going back) starts a new ``plc_run``.

A PLC without the ``sample.*`` block (a real HC900 with a custom map) is recorded from the
live loop tags instead, keyed by wall time.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import structlog

from hc900 import HC900Tuning, Tuning, sample
from hc900.sample import LevelSample
from hmi_client import data
from hmi_client.clock import SampleClock
from hmi_client.errors import PlcError
from hmi_client.tags import TagClient

log = structlog.get_logger("hmi_client")

SAMPLE_TAGS = sample.TAGS  # the sample block, one contiguous read
LIVE_TAGS = (
    "loop1.pv",
    "loop1.wsp",
    "loop1.out",
    "loop1.gain",
    "loop1.reset",
    "loop1.rate",
    "loop1.auto",
)
MAX_RATE_HZ = 200.0


@dataclass
class RecorderStats:
    rows: int = 0
    missed: int = 0
    gaps: int = 0
    reconnects: int = 0
    restarts: int = 0
    duplicates: int = 0


class SampleLog:
    """Turns the PLC's latched samples into rows: no duplicates, gaps and restarts flagged."""

    def __init__(self, out_dir: Path, *, fsync_every_s: float = 1.0) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        # Carry on from what this directory holds: a restarted HMI numbers runs on (a PLC
        # restarted meanwhile is a new plc_run) and does not record a sample twice.
        previous = data.last_row(out_dir)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        self.path = out_dir / f"process-{stamp}.csv"
        self.stats = RecorderStats()
        self._csv = data.AppendOnlyCsv(self.path, fsync_every_s=fsync_every_s)
        self.plc_run = previous.plc_run if previous is not None else 0
        self.last_scan: int | None = previous.scan if previous is not None else None
        self._resumed = previous is not None  # the first sample follows another session's
        self._last_fallbacks: int | None = None
        self.pending_flags: set[str] = set()
        self.every = 10  # scans per level-loop sample
        self.scan_s = 0.1

    def add(self, v: dict[str, float]) -> bool:
        """Record one read of the ``sample.*`` block; False if it was the sample already had."""
        scan = int(v["sample.scan"])
        flags = set(self.pending_flags)
        missed = 0
        if self.last_scan is not None:
            if scan == self.last_scan:
                self.stats.duplicates += 1
                return False
            if scan < self.last_scan:
                self.plc_run += 1
                self.stats.restarts += 1
                flags.add(data.FLAG_RESTART)
                self._last_fallbacks = None
            elif self._resumed and scan - self.last_scan != self.every:
                flags.add(data.FLAG_RECONNECT)  # another session's data before: not a gap of ours
            else:
                missed = max(0, (scan - self.last_scan) // self.every - 1)
        self._resumed = False
        if missed:
            flags.add(data.FLAG_GAP)
            self.stats.gaps += 1
            self.stats.missed += missed
        fallbacks = int(v["sample.fallbacks"])
        if self._last_fallbacks is not None and fallbacks > self._last_fallbacks:
            flags.add(data.FLAG_FALLBACK)
        row = data.Row.recorded(
            LevelSample.from_values(v), wall_time=time.time(), plc_run=self.plc_run,
            scan_s=self.scan_s, missed=missed, flags=";".join(sorted(flags)),
        )  # fmt: skip
        self._csv.append(row)
        self.stats.rows += 1
        self.pending_flags.clear()
        self.last_scan = scan
        self._last_fallbacks = fallbacks
        return True

    def add_live(self, v: dict[str, float], t0: float) -> None:
        """Record the live loop tags of a PLC without the sample block (wall-clock keyed)."""
        now = time.time()
        g = Tuning.from_hc900(
            HC900Tuning(gain=v["loop1.gain"], reset=v["loop1.reset"], rate=v["loop1.rate"])
        )
        row = data.Row(
            scan=self.stats.rows, pv=v["loop1.pv"], sp=v["loop1.wsp"], out=v["loop1.out"],
            u_hat=v["loop1.out"], gain=v["loop1.gain"], reset=v["loop1.reset"],
            rate=v["loop1.rate"], ktau=0.0, auto=int(v["loop1.auto"]), episode=0, flow_pv=0.0,
            pump_pct=0.0, fallbacks=0, valve_pct=100.0, flow_gain=0.0,
            wall_time=now, plc_run=self.plc_run, plant_time_s=round(now - t0, 3),
            kp=g.kp, ki=g.ki, kd=g.kd, missed=0, flags=";".join(sorted(self.pending_flags)),
        )  # fmt: skip
        self._csv.append(row)
        self.pending_flags.clear()
        self.stats.rows += 1

    def close(self) -> None:
        self._csv.close()


class Recorder:
    def __init__(
        self,
        plc: TagClient,
        out_dir: Path,
        *,
        rate_hz: float | None = None,
        fsync_every_s: float = 1.0,
    ) -> None:
        self.plc = plc
        self.out_dir = out_dir
        self.rate_hz = rate_hz
        self.log = SampleLog(out_dir, fsync_every_s=fsync_every_s)
        self.stats = self.log.stats
        self.path = self.log.path
        self._events = data.EventLog(out_dir)
        self._sampled = "sample.scan" in plc.map
        self._poll_s = 0.05
        self.clock = SampleClock(plc, self.log)  # follows the PLC: never holds it

    async def _configure(self) -> None:
        """Learn the PLC's pace (on every (re)connection: it may have restarted differently)."""
        if not self._sampled:
            self._poll_s = 1.0 / (self.rate_hz or 2.0)
            return
        level_dt = await self.clock.pace()
        speed = self.clock.speed
        if self.rate_hz:
            rate = self.rate_hz
        elif speed <= 0:  # as fast as possible: poll as fast as we may, record the gaps
            rate = MAX_RATE_HZ
        else:
            rate = min(MAX_RATE_HZ, max(2.0, 2.0 * speed / level_dt))
        self._poll_s = 1.0 / rate
        log.info(
            "recorder_configured",
            poll_hz=rate,
            scan_s=self.log.scan_s,
            level_dt_s=level_dt,
            speed=speed,
            path=str(self.path),
        )

    async def run(self, stop: asyncio.Event) -> RecorderStats:
        """Record until ``stop`` is set; the file stays readable whenever it ends."""
        t0 = time.time()
        connected = False
        delay = self.plc.conn.backoff_s
        next_poll = time.monotonic()
        try:
            while not stop.is_set():
                try:
                    if not connected:
                        await self.plc.connect()
                        await self._configure()
                        if self.log.last_scan is not None or self.stats.reconnects:
                            self._events.emit("plc_back", path=self.path.name)
                        else:
                            self._events.emit("recording_start", path=self.path.name,
                                              pv_span=list(self.plc.map.pv_span("loop1")))  # fmt: skip
                        connected = True
                        delay = self.plc.conn.backoff_s
                    if self._sampled:
                        await self.clock.read()
                    else:
                        self.log.add_live(await self.plc.read(*LIVE_TAGS), t0)
                except PlcError as exc:
                    if connected:
                        self.stats.reconnects += 1
                        self.log.pending_flags.add(data.FLAG_RECONNECT)
                        self._events.emit("plc_lost", error=str(exc), last_scan=self.log.last_scan)
                        log.warning("recorder_lost_plc", error=str(exc))
                    connected = False
                    await self.plc.close()
                    await _sleep_or_stop(stop, delay)
                    delay = min(max(delay * 2, 0.05), self.plc.conn.backoff_max_s)
                    next_poll = time.monotonic()
                    continue
                next_poll += self._poll_s
                wait = next_poll - time.monotonic()
                if wait < -self._poll_s:  # fell behind: do not try to catch up in a burst
                    next_poll = time.monotonic()
                await _sleep_or_stop(stop, max(0.0, wait))
        finally:
            self.log.close()
            self._events.close()
            await self.plc.close()
        log.info(
            "recorder_stopped",
            rows=self.stats.rows,
            missed=self.stats.missed,
            reconnects=self.stats.reconnects,
            path=str(self.path),
        )
        return self.stats


async def _sleep_or_stop(stop: asyncio.Event, seconds: float) -> None:
    if seconds <= 0:
        await asyncio.sleep(0)
        return
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), timeout=seconds)
