"""A blocking facade over TagClient for scripts and notebooks.

with SyncTagClient(PlcConnection(port=5020)) as plc:
    print(plc.read("loop1.pv")["loop1.pv"])
    plc.write({"loop1.wsp": 62.0})
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine, Mapping
from types import TracebackType
from typing import Any, TypeVar

from hc900 import HC900Tuning, Tuning
from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient

T = TypeVar("T")


class SyncTagClient:
    """TagClient driven by a private event loop (not for use inside a running loop)."""

    def __init__(self, conn: PlcConnection, **kw: Any) -> None:
        self._loop = asyncio.new_event_loop()
        self.client = TagClient(conn, **kw)

    def _run(self, coro: Coroutine[Any, Any, T]) -> T:
        return self._loop.run_until_complete(coro)

    def connect(self) -> None:
        self._run(self.client.connect())

    def close(self) -> None:
        if not self._loop.is_closed():
            self._run(self.client.close())
            self._loop.close()

    def read(self, *names: str) -> dict[str, float]:
        return self._run(self.client.read(*names))

    def write(self, values: Mapping[str, float]) -> None:
        self._run(self.client.write(values))

    def read_tuning(self, *, loop: int = 1) -> Tuning:
        return self._run(self.client.read_tuning(loop=loop))

    def write_tuning(self, t: Tuning, *, loop: int = 1) -> HC900Tuning:
        return self._run(self.client.write_tuning(t, loop=loop))

    def __enter__(self) -> SyncTagClient:
        self.connect()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
