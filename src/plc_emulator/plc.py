"""The soft-PLC as one object: scan engine + Modbus front end, with an ``async with`` lifecycle.

    async with SoftPlc(cfg) as plc:      # listening and scanning
        print(plc.port)
        await plc.wait()                 # until stop() (e.g. from a signal handler)

A start that fails half-way (port in use) undoes what it started before raising.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
from types import TracebackType
from typing import TextIO

import structlog

from labcore.config import ConfigInvalid
from labcore.tls import server_context
from plc_emulator.config import EmulatorConfig
from plc_emulator.modbus_server import ModbusFrontEnd
from plc_emulator.scan import ScanEngine

log = structlog.get_logger("plc_emulator")


def enter_realtime(priority: int) -> None:
    """Run this process's threads under SCHED_FIFO at ``priority`` (1-99): kernel threads and
    every normal process then wait for the scan, as on a PLC's own CPU. ``RealtimeRefused``
    names what is missing if the OS says no."""
    if not hasattr(os, "sched_setscheduler"):
        raise RealtimeRefused("realtime: SCHED_FIFO needs Linux")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise RealtimeRefused(f"realtime: a SCHED_FIFO priority is {lo}-{hi}, not {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise RealtimeRefused(
            "realtime: SCHED_FIFO needs root or CAP_SYS_NICE (or an rtprio limit in "
            "/etc/security/limits.conf); run without --realtime"
        ) from None


class RealtimeRefused(RuntimeError):
    """The OS would not give the scan a real-time priority."""


class SoftPlc:
    def __init__(self, cfg: EmulatorConfig, *, engine: ScanEngine | None = None) -> None:
        self.cfg = cfg
        self.engine = engine or ScanEngine(cfg)
        tls = cfg.tls
        self.front = ModbusFrontEnd(
            self.engine.image,
            host=cfg.host,
            port=cfg.port,
            unit=cfg.unit,
            sslctx=server_context(*tls) if tls else None,
            before_request=self.engine.scan_due,
        )
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.port = 0
        self._marker: TextIO | None = None
        if cfg.trace_marker is not None:
            self._marker = self._open_marker(cfg.trace_marker)

    def _open_marker(self, path: os.PathLike[str]) -> TextIO:
        """``path`` opened for one line per overrun, each written at once (line-buffered: a
        trace marker must come while the kernel's trace still holds what delayed the scan)."""
        try:
            f = open(path, "a", buffering=1, encoding="ascii")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ConfigInvalid("trace_marker", f"cannot write {path}: {exc.strerror}") from exc

        def mark(late_s: float, overruns: int) -> None:
            with contextlib.suppress(OSError):  # a marker must never stop the scan
                f.write(f"tanklab overrun {overruns} late_ms={late_s * 1000.0:.3f}\n")

        self.engine.on_overrun = mark
        return f

    def _close_marker(self) -> None:
        if self._marker is not None:
            self.engine.on_overrun = None
            self._marker.close()
            self._marker = None

    async def start(self) -> None:
        try:
            self.port = await self.front.start()
        except BaseException:
            self._close_marker()  # a PLC that never served keeps no file open
            raise
        # Everything built so far lives for the whole run: keep it out of the collector's
        # full passes, which otherwise pause the scan for tens of ms now and then.
        gc.collect()
        gc.freeze()
        try:
            self._task = asyncio.create_task(self.engine.run(self._stop), name="plc-scan")
        except BaseException:
            await self.front.stop()
            self._close_marker()
            raise
        log.info(
            "plc_started",
            host=self.cfg.host,
            port=self.port,
            tls=self.front.sslctx is not None,
            unit=self.cfg.unit,
            float_format=str(self.cfg.float_format),
            scan_ms=self.cfg.scan_ms,
            speed=self.cfg.speed,
            seed=self.engine.seed,
        )

    def stop(self) -> None:
        """Ask the PLC to stop (safe from a signal handler)."""
        self._stop.set()

    async def wait(self) -> None:
        """Until stopped; re-raises if the scan task died."""
        if self._task is not None:
            await self._task

    async def close(self) -> None:
        self._stop.set()
        if self._task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        await self.front.stop()
        self._close_marker()
        log.info(
            "plc_stopped",
            scans=self.engine.state.scan,
            plant_time_s=self.engine.plant_time,
            overruns=self.engine.overruns,
        )

    async def __aenter__(self) -> SoftPlc:
        await self.start()
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()
