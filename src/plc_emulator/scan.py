"""The scan engine: reads the register image, calls the pure rig core, writes back.

Plant time belongs to the PLC: every scan advances the plant by exactly ``scan_ms``; the wall
pace is ``scan_ms / speed``, kept against an absolute schedule (deadline n = start + n*period)
so that asyncio's ~1 ms sleep rounding does not accumulate. A scan that starts more than one
period late is an overrun: it is counted and the schedule restarts from now (plant time stays
exact; only the pace slips). At ``speed = 'max'`` scans run in batches of about 2 ms of wall
time between which the event loop serves clients; clients never see a half-updated image
because the image is published at the end of every batch.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import random
import secrets
import time
from collections import deque
from collections.abc import Callable

import structlog

from hc900 import (
    LEVEL,
    LoopTags,
    RegisterMap,
    Tag,
    Tuning,
    builtin_map,
    sample,
)
from plc_emulator.config import EmulatorConfig
from plc_emulator.image import RegisterImage, Write
from twotank import cascade
from twotank.cascade import LoopSettings, RigSettings, RigState

log = structlog.get_logger("plc_emulator")

_BATCH_WALL_S = 0.002  # at max speed: wall time per batch of scans before serving clients
_YIELDS_PER_BATCH = 6
# Paced scans: the last 5 ms before a deadline are waited out awake, polling the clock (measured
# on this 2-core VM: asleep to the deadline, a 2-min bench.soak at speed 50 had 97 overruns;
# awake for the last 5 ms, 1). With 100 ms scans that is 5 % of a core at speed 1 and all of
# one at speed 20 and above, as speed max takes.
_POLL_S = 0.005
# Under SCHED_FIFO (``realtime``) nothing of normal priority delays the wake-up, and epoll's
# whole-ms rounding is what is left: awake for the last half period, at most 1.5 ms (at speed
# 50, 2 ms scans, the scan sleeps half the time; a real-time task that never slept would be
# throttled by the kernel for 50 ms of every second).
_RT_POLL_S = 0.0015


def poll_window(period: float, *, realtime: bool) -> float:
    """How long before each deadline the paced scan stops sleeping and polls the clock, s:
    the last 5 ms (periods shorter than that all through), or under SCHED_FIFO the last half
    period, at most 1.5 ms."""
    return min(_RT_POLL_S, period / 2) if realtime else min(_POLL_S, period)


def load_map(cfg: EmulatorConfig) -> RegisterMap:
    """The built-in map with the tank's transmitter ranges, then the custom map file if any."""
    tank = cfg.plant
    regmap = (
        builtin_map()
        .with_pv_range("loop1", 0.0, tank.span_cm)
        .with_pv_range("loop2", 0.0, tank.flow_span_lpm)
    )
    return regmap.with_file(cfg.map_file) if cfg.map_file is not None else regmap


class ScanEngine:
    """The soft-PLC's program: loops, plant, watchdog and statistics over a register image."""

    def __init__(self, cfg: EmulatorConfig, regmap: RegisterMap | None = None) -> None:
        self.cfg = cfg
        self.image = RegisterImage(regmap or load_map(cfg), cfg.float_format)
        # the level transmitter's range, from the map (the built-in: 0-100 cm, 1 cm = 1 %)
        self.level_span = self.image.map.pv_span("loop1")
        self.flow_span = self.image.map.pv_span("loop2")  # the built-in: 0-30 L/min
        self.image.policy = self._policy
        self.dt = cfg.scan_ms / 1000.0
        self.reseed(cfg.seed if cfg.seed is not None else secrets.randbits(32))
        self._noise = 0.0
        self._local_sp = {"loop1": cfg.level_sp_cm, "loop2": cfg.flow.sp}
        self._init_image()
        self._settings = self._read_settings()
        self.state: RigState = cascade.initial_state(
            self._settings, cfg.initial_level_cm, cfg.plant, self.dt
        )
        self._last_heartbeat_t = 0.0
        self._tripped = False
        self._reset_rig = False
        self.fallbacks = 0
        self.overruns = 0
        # called with (how late, s; overruns so far) at each overrun, where one is counted
        self.on_overrun: Callable[[float, int], None] | None = None
        self.scan_last_ms = 0.0
        self.scan_max_ms = 0.0
        self.start_log: deque[float] | None = None  # wall start times, when a caller wants them
        # the paced schedule: scan k is due at start + k * period (None while held or unpaced)
        self._sched_start: float | None = None
        self._sched_k = 0
        self._period = 0.0
        self._scans_left: int | None = None
        self._sample: list[tuple[str, float]] = []
        self.publish()

    # ----- set-up ------------------------------------------------------------------------
    def _init_image(self) -> None:
        cfg = self.cfg
        img = self.image
        for n, loop in (("loop1", cfg.level), ("loop2", cfg.flow)):
            hc = loop.to_hc900()
            img.set_many(LoopTags.named(n).tuning_values(hc).items())
            img.set_many(
                [
                    (f"{n}.ktau", loop.ktau),
                    (f"{n}.tf", loop.tf),
                    (f"{n}.dt_s", loop.dt_s),
                    (f"{n}.cycle_s", loop.dt_s),
                    (f"{n}.direction", 1.0),
                    (f"{n}.out_lo", loop.out_lo),
                    (f"{n}.out_hi", loop.out_hi),
                    (f"{n}.auto", 1.0 if loop.auto else 0.0),
                    (f"{n}.wsp", self._local_sp[n]),
                ]
            )
        img.set_many(
            [
                ("loop1.sp_lo", self.level_span[0]),
                ("loop1.sp_hi", self.level_span[1]),
                ("loop1.remote", 0.0),
                ("loop2.sp_lo", self.flow_span[0]),
                ("loop2.sp_hi", self.flow_span[1]),
                ("loop2.remote", 1.0),
            ]
        )
        safe = cfg.safe.to_hc900()
        img.set_many(
            [
                ("loop1.safe_gain", safe.gain),
                ("loop1.safe_reset", safe.reset),
                ("loop1.safe_rate", safe.rate),
                ("plant.outflow_valve_pct", cfg.valve_pct),
                ("plant.noise_cm", cfg.noise_cm),
                ("lab.watchdog_s", cfg.watchdog_s),
                ("lab.scan_ms", cfg.scan_ms),
                ("lab.speed", 0.0 if cfg.max_speed else float(cfg.speed)),
                ("plant.pump_run", 1.0),
                ("lab.hold_at_scan", 1.0 if cfg.start_held else 0.0),
                ("lab.seed", float(self.seed)),
            ]
        )

    def _loop_settings(self, n: str, every: int, pv_span: tuple[float, float]) -> LoopSettings:
        v = self.image.values
        g = Tuning.from_hc900(LoopTags.named(n).read_tuning(v), ktau=v[f"{n}.ktau"], tf=v[f"{n}.tf"])
        return LoopSettings(
            gains=g.law(),
            every=every,
            sp=self._local_sp[n],
            auto=v[f"{n}.auto"] >= 0.5,
            remote=v[f"{n}.remote"] >= 0.5,
            manual_out=v[f"{n}.out"],
            out_lo=v[f"{n}.out_lo"],
            out_hi=v[f"{n}.out_hi"],
            pv_lo=pv_span[0],
            pv_hi=pv_span[1],
        )

    def _scans(self, dt_s: float) -> int:
        return max(1, round(dt_s / self.dt))

    def _read_settings(self) -> RigSettings:
        v = self.image.values
        level = self._loop_settings("loop1", self._scans(v["loop1.dt_s"]), self.level_span)
        flow = self._loop_settings("loop2", self._scans(v["loop2.dt_s"]), self.flow_span)
        if level.remote:
            level = level._replace(sp=v["loop1.rsp"])
        return RigSettings(level, flow, v["plant.outflow_valve_pct"], v["plant.pump_run"] >= 0.5)

    # ----- what a client may write -------------------------------------------------------
    def _policy(self, tag: Tag, value: float) -> str | None:
        v = self.image.values
        name = tag.name
        loop, _, field = name.partition(".")
        if field == "out" and v[f"{loop}.auto"] >= 0.5:
            return "the output is writable in manual only"
        if name == "loop2.rsp":
            return "wired to loop1.out (cascade)"
        if field == "wsp" and not v[f"{loop}.sp_lo"] <= value <= v[f"{loop}.sp_hi"]:
            return f"outside the setpoint limits {v[f'{loop}.sp_lo']:g}..{v[f'{loop}.sp_hi']:g}"
        if field == "out_lo" and value >= v[f"{loop}.out_hi"]:
            return "must be below out_hi"
        if field == "out_hi" and value <= v[f"{loop}.out_lo"]:
            return "must be above out_lo"
        if field == "dt_s":
            scans = value / self.dt
            if abs(scans - round(scans)) > 1e-3 or round(scans) < 1:
                return f"must be a whole number of {self.cfg.scan_ms:g} ms scans"
        return None

    def reseed(self, seed: int) -> None:
        """Seed the measurement noise and, a stream of their own (so that turning them on leaves
        the noise of a seeded run as it was), the agent's exploration steps."""
        self.seed = seed
        self._rng = random.Random(seed)
        self._explore_rng = random.Random(f"{seed}:explore")

    def _apply(self, writes: list[Write]) -> None:
        img = self.image
        for w in writes:
            loop, _, field = w.tag.partition(".")
            if field == "wsp":
                self._local_sp[loop] = w.value
            elif w.tag == "lab.heartbeat" or w.tag == "lab.watchdog_s":
                self._last_heartbeat_t = self.plant_time
                if self._tripped:
                    self._tripped = False
                    log.info("watchdog_cleared", plant_time_s=self.plant_time)
            elif w.tag == "lab.fallback" and w.value:
                self.fall_back("requested")
                img.set("lab.fallback", 0.0)
            elif field == "dt_s":
                img.set(f"{loop}.cycle_s", w.value)
            elif w.tag == "lab.seed":
                self.reseed(int(w.value))
                log.info("reseeded", seed=self.seed, plant_time_s=self.plant_time)
            elif w.tag == "lab.reset_rig" and w.value:
                self._reset_rig = True
                img.set("lab.reset_rig", 0.0)

    def fall_back(self, reason: str) -> None:
        """Put the level loop on its safe gains."""
        v = self.image.values
        self.image.set_many((t, v[s]) for t, s in zip(LEVEL.tuning, LEVEL.safe_tuning, strict=True))
        self.fallbacks += 1
        log.warning(
            "safe_gains_applied",
            reason=reason,
            plant_time_s=self.plant_time,
            gain=v["loop1.safe_gain"],
            reset=v["loop1.safe_reset"],
            rate=v["loop1.safe_rate"],
        )

    # ----- the scan ----------------------------------------------------------------------
    @property
    def plant_time(self) -> float:
        return self.state.scan * self.dt

    def scan_once(self) -> None:
        """One scan: latch writes, run the rig for ``scan_ms`` of plant time, check the watchdog."""
        writes = self.image.drain()
        if writes:
            self._apply(writes)
            self._settings = self._read_settings()
            if self._reset_rig:  # at rest again, with the settings written with the request
                self._reset_rig = False
                rest = cascade.initial_state(
                    self._settings, self.cfg.initial_level_cm, self.cfg.plant, self.dt
                )
                self.state = rest._replace(scan=self.state.scan)
                # a loop in manual holds the rest output too, not the one written before
                self.image.set_many([("loop1.out", rest.level.out), ("loop2.out", rest.flow.out)])
                self._settings = self._read_settings()
                log.info("rig_reset", plant_time_s=self.plant_time)
        noise_sd = self.image.values["plant.noise_cm"]
        self._noise = self._rng.gauss(0.0, noise_sd) if noise_sd > 0 else 0.0
        scan = self.state.scan
        sampled = scan % self._settings.level.every == 0
        explore_sd = self.image.values["lab.explore_pct"]
        dither = 0.0
        if sampled and explore_sd > 0:  # N(0, sd) clipped at 3 sd: bounded, as exploration must be
            dither = min(
                max(self._explore_rng.gauss(0.0, explore_sd), -3 * explore_sd), 3 * explore_sd
            )
        pv_seen = self.state.level_seen() + self._noise
        self.state = cascade.scan(
            self.state, self._settings, self.dt, self.cfg.plant, self._noise, dither
        )
        if sampled:
            self._latch_sample(scan, pv_seen)
        wd = self.image.values["lab.watchdog_s"]
        if wd > 0 and not self._tripped and self.plant_time - self._last_heartbeat_t > wd:
            self._tripped = True
            log.warning("watchdog_tripped", plant_time_s=self.plant_time, timeout_s=wd)
            self.fall_back("watchdog")
            self._settings = self._read_settings()
        if self.image.pending:  # gains applied by a fallback
            self._settings = self._read_settings()

    def _latch_sample(self, scan: int, pv: float) -> None:
        """Keep the level loop's sample just taken (published as the ``sample.*`` block).

        Each field latches its ``source`` (``hc900.sample``): the values this scan computed,
        else the register image as this scan left it.
        """
        lv = self.state.level
        x = self.state.plant
        now: dict[str, float] = {
            "plant.scan_count": scan, "loop1.pv": pv, "loop1.wsp": lv.wsp, "loop1.out": lv.out,
            "loop1.u_hat": lv.pid.u_hat, "loop1.auto": 1.0 if self._settings.level.auto else 0.0,
            "plant.inflow_lpm": x.inflow_lpm, "plant.pump_pct": x.pump_pct,
            "lab.fallback_count": self.fallbacks, "plant.outflow_valve_pct": self._settings.valve_pct,
        }  # fmt: skip
        latched = collections.ChainMap(now, self.image.values)
        self._sample = [(f.tag, latched[f.source]) for f in sample.FIELDS]

    def advance(self, scans: int) -> None:
        """Run ``scans`` scans as fast as possible, then publish (tests, benchmarks)."""
        for _ in range(scans):
            self.scan_once()
        self.publish()

    def publish(self) -> None:
        """Write the live values into the register image."""
        s = self.state
        x = s.plant
        pv_level = s.level_seen() + self._noise
        auto1 = self.image.values["loop1.auto"] >= 0.5
        auto2 = self.image.values["loop2.auto"] >= 0.5
        # The working SP a client reads is the one in force from the next scan on: an operator's
        # write shows at once (the loop state only learns it at its next sample).
        v = self.image.values
        wsp1 = v["loop1.rsp"] if v["loop1.remote"] >= 0.5 else v["loop1.wsp"]
        rsp2 = cascade.flow_sp_from_level_out(s.level.out, self._settings.flow)
        wsp2 = rsp2 if v["loop2.remote"] >= 0.5 else v["loop2.wsp"]
        items: list[tuple[str, float]] = [
            ("loop1.pv", pv_level),
            ("loop1.wsp", wsp1),
            ("loop1.dev", wsp1 - pv_level),
            ("loop1.status", (1 if auto1 else 0) | (4 if self._settings.level.remote else 0)),
            ("loop2.pv", x.inflow_lpm),
            ("loop2.rsp", rsp2),
            ("loop2.wsp", wsp2),
            ("loop2.dev", wsp2 - x.inflow_lpm),
            ("loop2.status", (1 if auto2 else 0) | (4 if self._settings.flow.remote else 0)),
            ("plant.time_s", self.plant_time),
            ("plant.scan_count", s.scan),
            ("plant.level_cm", x.level_cm),
            ("plant.inflow_lpm", x.inflow_lpm),
            ("plant.outflow_lpm", x.outflow_lpm),
            ("plant.pump_pct", x.pump_pct),
            ("ai.level_cm", pv_level),
            ("ai.inflow_lpm", x.inflow_lpm),
            ("ai.outflow_lpm", x.outflow_lpm),
            ("ai.pump_pct", x.pump_pct),
            ("ai_in.level_cm", pv_level),
            ("ai_in.inflow_lpm", x.inflow_lpm),
            ("ai_in.outflow_lpm", x.outflow_lpm),
            ("ai_in.pump_pct", x.pump_pct),
            ("lab.scan_last_ms", self.scan_last_ms),
            ("lab.scan_max_ms", self.scan_max_ms),
            ("lab.overruns", self.overruns),
            ("lab.fallback_count", self.fallbacks),
            ("plant.level_high", float(x.level_cm >= 0.95 * self.cfg.plant.height_cm)),
            ("plant.level_low", float(x.level_cm <= 0.05 * self.cfg.plant.height_cm)),
            ("lab.watchdog_tripped", float(self._tripped)),
        ]
        if auto1:
            items.append(("loop1.out", s.level.out))
        if auto2:
            items.append(("loop2.out", s.flow.out))
        items += self._sample
        present = self.image.values
        self.image.set_many(item for item in items if item[0] in present)

    # ----- pacing ------------------------------------------------------------------------
    def _timed_scan(self) -> None:
        t = time.perf_counter()
        self.scan_once()
        ms = (time.perf_counter() - t) * 1000.0
        self.scan_last_ms = ms
        if ms > self.scan_max_ms:
            self.scan_max_ms = ms

    @property
    def held(self) -> bool:
        """True while ``lab.hold_at_scan`` asks the PLC to wait (an HMI stepping in lockstep)."""
        hold = self.image.values.get("lab.hold_at_scan", 0.0)
        return hold > 0 and self.state.scan >= hold

    async def _wait_while_held(self, stop: asyncio.Event) -> bool:
        """Serve clients without scanning until released; True if it held at all."""
        if not self.held:
            return False
        self.publish()
        woke = asyncio.Event()
        self.image.on_write = woke.set
        try:
            while self.held and not stop.is_set():
                woke.clear()
                # a write to lab.hold_at_scan shows in the image at once: no scan needed to see it
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(woke.wait(), timeout=0.5)
        finally:
            self.image.on_write = None
        return True

    async def run(self, stop: asyncio.Event, *, max_scans: int | None = None) -> None:
        """Scan until ``stop`` is set (or ``max_scans`` scans have run)."""
        done = 0
        log.info("scan_started", scan_ms=self.cfg.scan_ms, speed=self.cfg.speed, seed=self.seed)
        if self.cfg.max_speed:
            while not stop.is_set() and (max_scans is None or done < max_scans):
                await self._wait_while_held(stop)
                batch_end = time.perf_counter() + _BATCH_WALL_S
                while (
                    time.perf_counter() < batch_end
                    and (max_scans is None or done < max_scans)
                    and not self.held
                ):
                    self._timed_scan()
                    done += 1
                self.publish()
                # A request takes several loop iterations through pymodbus (data, handler,
                # task, datastore, reply): give it those before the next batch.
                for _ in range(_YIELDS_PER_BATCH):
                    await asyncio.sleep(0)
            return
        assert not isinstance(self.cfg.speed, str)
        period = self._period = self.dt / self.cfg.speed
        poll = poll_window(period, realtime=bool(self.cfg.realtime))
        self._scans_left = max_scans
        await asyncio.sleep(0)  # let the caller finish starting up before the clock starts
        self._sched_start, self._sched_k = time.monotonic(), 0
        try:
            while not stop.is_set() and self._scans_left != 0:
                if self.held:
                    self._sched_start = None  # no scan falls due while held
                    await self._wait_while_held(stop)
                    self._sched_start, self._sched_k = time.monotonic(), 0  # a hold is no overrun
                    continue
                assert self._sched_start is not None
                deadline = self._sched_start + self._sched_k * period
                now = time.monotonic()
                if now < deadline - poll:
                    try:
                        await asyncio.wait_for(stop.wait(), timeout=deadline - poll - now)
                        break
                    except TimeoutError:
                        pass
                else:
                    # behind schedule (a speed this machine cannot keep): still give the server
                    # its turn, or clients starve while the scan catches up
                    await asyncio.sleep(0)
                if self._sched_start is None or self.held:
                    continue  # a client's request held the plant meanwhile
                # A process asleep in epoll wakes up late: epoll rounds up to whole ms, and a
                # busy machine or a VM's idle vCPU adds ms more. So the last _POLL_S before a
                # deadline is waited out awake, the event loop serving clients meanwhile.
                deadline = self._sched_start + self._sched_k * period
                while time.monotonic() < deadline and self._sched_start is not None:  # noqa: ASYNC110 - polling is the point
                    await asyncio.sleep(0)
                self.scan_due()
        finally:
            self._sched_start = None

    def scan_due(self) -> int:
        """Run every paced scan whose deadline has passed, now; how many ran.

        The scan task calls it at each deadline, and the Modbus server before each request it
        answers: as on a PLC, the scan comes before communications, so a burst of requests
        (64 clients polling in step) delays a scan by one request, not by the whole burst."""
        if self._sched_start is None:
            return 0
        ran = 0
        period = self._period
        now = time.monotonic()  # only scans due by now: at a speed it cannot keep, one a call
        while self._scans_left != 0 and not self.held:
            deadline = self._sched_start + self._sched_k * period
            if now < deadline:
                break
            if now - deadline > period:
                self.overruns += 1
                if self.on_overrun is not None:
                    self.on_overrun(now - deadline, self.overruns)
                if self.overruns & (self.overruns - 1) == 0:  # 1, 2, 4, 8, ...: no log floods
                    log.warning(
                        "scan_overrun", late_ms=(now - deadline) * 1000.0, overruns=self.overruns
                    )
                self._sched_start, self._sched_k = now, 0
            if self.start_log is not None:
                self.start_log.append(time.monotonic())
            self._timed_scan()
            self.publish()
            self._sched_k += 1
            ran += 1
            if self._scans_left is not None:
                self._scans_left -= 1
        return ran
