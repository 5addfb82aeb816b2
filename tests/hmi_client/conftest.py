"""Two front doors to the same PLC: in-process (the register image) and over Modbus/TCP."""

from __future__ import annotations

from typing import Any

import pytest

from hc900 import Table
from hmi_client.errors import RequestRefused
from plc_emulator.errors import RequestRejected
from plc_emulator.image import RegisterImage


class ImageTransport:
    """A Transport straight onto a soft-PLC's register image (no sockets), counting requests."""

    def __init__(self, image: RegisterImage, call: Any) -> None:
        self.image = image
        self.call = call  # runs a function on the PLC's thread
        self.requests = 0

    async def connect(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def _do(self, fn: Any) -> Any:
        self.requests += 1
        try:
            return self.call(fn)
        except RequestRejected as exc:
            raise RequestRefused(int(exc.code), exc.reason) from exc

    async def read(self, table: Table, address: int, count: int) -> list[int]:
        return list(self._do(lambda: self.image.read(table, address, count)))

    async def write_registers(self, address: int, words: list[int]) -> None:
        self._do(lambda: self.image.write(Table.HOLDING, address, words))

    async def write_register(self, address: int, word: int) -> None:
        self._do(lambda: self.image.write(Table.HOLDING, address, [word], single=True))

    async def write_coil(self, address: int, on: bool) -> None:
        self._do(lambda: self.image.write(Table.COIL, address, [1 if on else 0]))


class CountingTransport:
    """Wraps a transport and counts what goes out."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.reads = 0
        self.writes = 0

    async def connect(self) -> None:
        await self.inner.connect()

    async def close(self) -> None:
        await self.inner.close()

    async def read(self, table: Table, address: int, count: int) -> list[int]:
        self.reads += 1
        return list(await self.inner.read(table, address, count))

    async def write_registers(self, address: int, words: list[int]) -> None:
        self.writes += 1
        await self.inner.write_registers(address, words)

    async def write_register(self, address: int, word: int) -> None:
        self.writes += 1
        await self.inner.write_register(address, word)

    async def write_coil(self, address: int, on: bool) -> None:
        self.writes += 1
        await self.inner.write_coil(address, on)


@pytest.fixture(params=["in-process", "modbus"])
def front_door(request: pytest.FixtureRequest) -> str:
    return request.param
