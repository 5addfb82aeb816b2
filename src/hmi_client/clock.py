"""The PLC's level-loop samples as a clock: its pace, and its samples one at a time.

The recorder and the experiment runner both take their time from the PLC, not from the wall:
each learns the pace here (:func:`plc_pace`, on every (re)connection), reads the latched
``sample.*`` block here (:meth:`SampleClock.read`: one request, one consistent sample) and hands
it to the same sink (``hmi_client.recorder.SampleLog``). The runner also steps the PLC sample by
sample (:meth:`SampleClock.next_sample`): against the emulator in lockstep
(``lab.hold_at_scan``: the plant advances one level-loop sample and waits), against a PLC
without that register by following it. While a clock runs it keeps the PLC's watchdog fed
(``lab.heartbeat``) where the watchdog is on.
"""

from __future__ import annotations

import asyncio
import time
from typing import NamedTuple, Protocol

from hc900 import sample
from hc900.sample import LevelSample
from hmi_client.errors import HmiError, PlcRestarted
from hmi_client.tags import TagClient

HOLD = "lab.hold_at_scan"
_NO_SAMPLE_S = 30.0  # wall s without a new sample before a run gives up


class ClockError(HmiError):
    """The PLC's clock cannot be followed (no new sample, no lockstep register)."""


async def plc_pace(plc: TagClient) -> tuple[float, int, float]:
    """(scan period s, scans per level-loop sample, speed) as the PLC reports them."""
    if "lab.scan_ms" not in plc.map:  # a stock HC900: its own scan; assume 1 s samples
        dt = (await plc.read("loop1.dt_s"))["loop1.dt_s"] if "loop1.dt_s" in plc.map else 1.0
        return dt, 1, 1.0
    v = await plc.read("lab.scan_ms", "loop1.dt_s", "lab.speed")
    scan_s = v["lab.scan_ms"] / 1000.0
    return scan_s, max(1, round(v["loop1.dt_s"] / scan_s)), v["lab.speed"]


class LoopTiming(NamedTuple):
    """The level loop's timing as the PLC runs it."""

    dt: float  # sample time, s
    every: int  # scans per sample
    tf: float  # derivative filter coefficient


async def level_loop_law(plc: TagClient, default_tf: float = 0.1) -> LoopTiming:
    """The level loop's sample time (s, whole scans) and derivative filter Tf as the PLC runs
    them (Tf ``default_tf`` where the map has no ``loop1.tf``, as on a stock HC900)."""
    scan_s, every, _ = await plc_pace(plc)
    tf = (await plc.read("loop1.tf"))["loop1.tf"] if "loop1.tf" in plc.map else default_tf
    return LoopTiming(scan_s * every, every, tf)


class SampleSink(Protocol):
    """Where read samples go (``hmi_client.recorder.SampleLog``)."""

    scan_s: float
    every: int

    def add(self, v: dict[str, float]) -> bool: ...


class SampleClock:
    """The level loop's samples, read from the PLC's ``sample.*`` block and handed to a sink."""

    def __init__(self, plc: TagClient, sink: SampleSink) -> None:
        self.plc = plc
        self.sink = sink
        self.lockstep = False
        self.dt = 1.0
        self.speed = 1.0
        self.last: LevelSample | None = None
        self._heartbeat = False
        self._beats = 0
        self._last_beat = 0.0

    async def pace(self) -> float:
        """Learn the PLC's pace (on every (re)connection: it may have restarted differently);
        the level-loop sample time, s."""
        scan_s, every, self.speed = await plc_pace(self.plc)
        self.sink.scan_s, self.sink.every = scan_s, every
        self.dt = scan_s * every
        return self.dt

    async def read(self) -> tuple[LevelSample, bool]:
        """The sample the PLC holds now, and whether the sink took it as new."""
        v = await self.plc.read(*sample.TAGS)
        return LevelSample.from_values(v), self.sink.add(v)

    async def start(self, lockstep: bool | None = None) -> None:
        """Pace, lockstep (None: where the PLC can), the watchdog, the sample in force."""
        await self.pace()
        can = HOLD in self.plc.map
        self.lockstep = can if lockstep is None else lockstep
        if self.lockstep and not can:
            raise ClockError(f"lockstep asked for, but the PLC's map has no {HOLD}")
        if self.lockstep:
            await self.plc.write({HOLD: 1})  # hold wherever it is now
        self._heartbeat = (
            "lab.watchdog_s" in self.plc.map
            and (await self.plc.read("lab.watchdog_s"))["lab.watchdog_s"] > 0
        )
        self.last = LevelSample.from_values(await self.plc.read(*sample.TAGS))

    @property
    def scan(self) -> int:
        """The scan of the last sample read."""
        if self.last is None:
            raise ClockError("the sample clock has not started")
        return self.last.scan

    @property
    def every(self) -> int:
        return self.sink.every

    async def next_sample(self) -> LevelSample:
        """The next level-loop sample (handed to the sink before it is returned)."""
        last_scan = self.scan
        if self.lockstep:
            await self.plc.write({HOLD: last_scan + self.every + 1})
        deadline = time.monotonic() + _NO_SAMPLE_S + (0 if self.lockstep else 10 * self.dt)
        while True:
            v = await self.plc.read(*sample.TAGS)
            if int(v["sample.scan"]) < last_scan:
                self.sink.add(v)  # recorded, flagged as a restart, in a new plc_run
                raise PlcRestarted(
                    f"the PLC restarted: its sample scan went from {last_scan} back to "
                    f"{int(v['sample.scan'])}"
                )
            if int(v["sample.scan"]) != last_scan:
                break
            if time.monotonic() > deadline:
                raise ClockError(f"the PLC produced no new level-loop sample in {_NO_SAMPLE_S:g} s")
            await asyncio.sleep(self._poll_s())
        self.sink.add(v)
        self.last = LevelSample.from_values(v)
        if self._heartbeat and time.monotonic() - self._last_beat > 0.5:
            self._beats += 1
            await self.plc.write({"lab.heartbeat": float(self._beats % 1_000_000)})
            self._last_beat = time.monotonic()
        return self.last

    def _poll_s(self) -> float:
        """The pause between reads while a sample is due. Free-running: a quarter of a sample.
        In lockstep the sample comes ``dt / speed`` wall seconds after its hold is released:
        an eighth of that, at most 20 ms (at speed max, none), so that the HMI neither waits
        long nor floods the PLC with reads while it scans."""
        if not self.lockstep:
            return min(0.02, self.dt / 4)
        return 0.0 if self.speed <= 0 else min(0.02, self.dt / self.speed / 8)

    async def same_plc(self) -> None:
        """PlcRestarted if the PLC restarted since the last sample (its scan counter went
        back); for the waits between samples. A PLC without ``plant.scan_count`` passes."""
        if self.last is None or "plant.scan_count" not in self.plc.map:
            return
        scan = int((await self.plc.read("plant.scan_count"))["plant.scan_count"])
        if scan < self.last.scan:
            raise PlcRestarted(
                f"the PLC restarted: its scan counter went from {self.last.scan} back to {scan}"
            )

    async def release(self) -> None:
        """Let a held plant run freely again."""
        if self.lockstep:
            await self.plc.write({HOLD: 0})
