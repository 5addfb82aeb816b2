"""What a Gymnasium environment steps: a PLC reached over Modbus/TCP through the HMI's tag
client, on an event loop of the environment's own, with its sample clock in lockstep; without a
host, a soft-PLC process of the environment's own on a free loopback port.

Gymnasium's API is synchronous and the HMI's client is asyncio: each environment runs its own
loop (``asyncio.new_event_loop``) and drives it one call at a time, so environments in threads
or in ``AsyncVectorEnv``'s processes do not share one.
"""

from __future__ import annotations

import asyncio
import contextlib
import tempfile
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

from hc900.sample import LevelSample
from hmi_client.clock import SampleClock, level_loop_law
from hmi_client.config import PlcConnection
from hmi_client.errors import HmiError
from hmi_client.tags import TagClient
from tanklab.parts import Part, free_port, held_plc, wait_for_port

T = TypeVar("T")

SEED_TAG = "lab.seed"
RESET_TAG = "lab.reset_rig"


class _Unrecorded:
    """A sample sink that keeps nothing (an environment's samples are its observations)."""

    scan_s = 0.1
    every = 10

    def add(self, v: dict[str, float]) -> bool:
        return True


class PlcSession:
    """A PLC for one environment. ``speed`` and ``noise_cm`` set up the soft-PLC it starts
    (``host=None``); a PLC at ``host`` runs at its own pace, which lockstep follows."""

    def __init__(
        self,
        *,
        host: str | None,
        port: int,
        unit: int,
        speed: str | float,
        noise_cm: float | None,
        timeout_s: float,
    ) -> None:
        self._loop = asyncio.new_event_loop()
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self.part: Part | None = None
        self.plc: TagClient | None = None
        self._clock: SampleClock | None = None
        try:
            if host is None:
                host, port = "127.0.0.1", free_port()
                self._start_plc(port, speed, noise_cm)
            self.address = (host, port)
            self.plc = TagClient(
                PlcConnection(host=host, port=port, unit=unit, timeout_s=timeout_s, retries=1)
            )
            self.run(self.plc.connect())
            self._clock = SampleClock(self.plc, _Unrecorded())
            self.run(self._clock.start(lockstep=True))
            self.timing = self.run(level_loop_law(self.plc))
        except BaseException:
            self.close()
            raise

    def _start_plc(self, port: int, speed: str | float, noise_cm: float | None) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="tanklab-env-")
        log = Path(self._tmp.name) / "plc.log"
        self.part = held_plc(port, log, speed=str(speed), seed=0, noise_cm=noise_cm)
        self.part.start()
        wait_for_port(port, self.part)

    def run(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run one coroutine of the session to its end."""
        return self._loop.run_until_complete(coro)

    @property
    def tags(self) -> TagClient:
        assert self.plc is not None, "the session is closed"
        return self.plc

    @property
    def clock(self) -> SampleClock:
        assert self._clock is not None, "the session is closed"
        return self._clock

    def read(self, *names: str) -> dict[str, float]:
        return self.run(self.tags.read(*names))

    def write(self, values: dict[str, float]) -> None:
        self.run(self.tags.write(values))

    def next_sample(self) -> LevelSample:
        """The plant advanced by one level-loop sample (lockstep), and that sample."""
        return self.run(self.clock.next_sample())

    def current(self) -> LevelSample:
        """The sample the PLC holds now."""
        return self.run(self.clock.read())[0]

    def reset_rig(self, values: dict[str, float]) -> bool:
        """Write ``values`` and, where the map has ``lab.reset_rig`` (the emulator), put the rig
        back at rest at its initial level with them; whether it could. Both take effect at the
        next scan, together."""
        can = RESET_TAG in self.tags.map
        self.write({**values, **({RESET_TAG: 1.0} if can else {})})
        return can

    def seed(self, seed: int) -> None:
        """Reseed the PLC's measurement noise (where its map has ``lab.seed``: the emulator)."""
        if SEED_TAG in self.tags.map:
            self.write({SEED_TAG: float(seed % 2**32)})

    def close(self) -> None:
        if self.plc is not None:
            plc, clock, self.plc, self._clock = self.plc, self._clock, None, None
            if clock is not None and self.part is None:  # a PLC of others: let it run again
                with contextlib.suppress(HmiError):
                    self.run(clock.release())
            self.run(plc.close())
        if self.part is not None:
            self.part.stop()
            self.part = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        if not self._loop.is_closed():
            self._loop.close()
