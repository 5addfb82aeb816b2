"""The HMI's Modbus/TCP transport: the only module of hmi_client that imports pymodbus.

It moves words and bits, nothing else; tag names, units and ranges live in ``tags``. pymodbus
errors are translated here into the package's own (``raise ... from exc``). Reads of up to 127
registers (the HC900's limit, above pymodbus's 125) go through a request class of our own.
"""

from __future__ import annotations

import asyncio
import logging
import ssl
from typing import Any, Protocol

from pymodbus.client import AsyncModbusTcpClient, AsyncModbusTlsClient
from pymodbus.exceptions import ConnectionException, ModbusIOException
from pymodbus.pdu import ModbusPDU
from pymodbus.pdu.register_message import ReadHoldingRegistersRequest, ReadInputRegistersRequest

from hc900 import Table
from hmi_client.errors import PlcTimeout, PlcUnavailable, RequestRefused

# pymodbus logs connection failures itself; they reach the user as our errors instead.
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


class Transport(Protocol):
    """What the tag client needs from a way to the PLC (a test may supply another)."""

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def read(self, table: Table, address: int, count: int) -> list[int]: ...
    async def write_registers(self, address: int, words: list[int]) -> None: ...
    async def write_register(self, address: int, word: int) -> None: ...
    async def write_coil(self, address: int, on: bool) -> None: ...


class _ReadHolding127(ReadHoldingRegistersRequest):
    MAX_COUNT = 127


class _ReadInput127(ReadInputRegistersRequest):
    MAX_COUNT = 127


class ModbusTransport:
    """An asyncio Modbus/TCP master for one PLC."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        unit: int,
        timeout_s: float,
        sslctx: ssl.SSLContext | None = None,
    ) -> None:
        self.host, self.port, self.unit, self.timeout_s = host, port, unit, timeout_s
        self.sslctx = sslctx  # Modbus/TCP Security when set (labcore.tls.client_context)
        self._client: AsyncModbusTcpClient | None = None
        self._lock = asyncio.Lock()  # one request at a time on one connection

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}{' (TLS)' if self.sslctx else ''} unit {self.unit}"

    async def connect(self) -> None:
        await self.close()
        # pymodbus's own reconnect is off: the tag client owns retries and backoff.
        client: AsyncModbusTcpClient
        if self.sslctx is None:
            client = AsyncModbusTcpClient(
                self.host, port=self.port, timeout=self.timeout_s, retries=0, reconnect_delay=0
            )
        else:
            client = AsyncModbusTlsClient(
                self.host,
                port=self.port,
                sslctx=self.sslctx,
                timeout=self.timeout_s,
                retries=0,
                reconnect_delay=0,
            )
        try:
            ok = await asyncio.wait_for(client.connect(), timeout=self.timeout_s + 1)
        except (TimeoutError, OSError) as exc:
            client.close()
            raise PlcUnavailable(f"cannot connect to {self.where}: {exc!r}") from exc
        if not ok:
            client.close()
            raise PlcUnavailable(f"cannot connect to {self.where}")
        self._client = client

    async def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    @property
    def connected(self) -> bool:
        return self._client is not None and self._client.connected

    async def _call(self, what: str, request: Any) -> ModbusPDU:
        if self._client is None or not self._client.connected:
            raise PlcUnavailable(f"not connected to {self.where}")
        async with self._lock:
            try:
                response: ModbusPDU = await asyncio.wait_for(
                    request(self._client), timeout=self.timeout_s + 1
                )
            except TimeoutError as exc:
                await self.close()
                raise PlcTimeout(
                    f"{what}: no answer from {self.where} in {self.timeout_s:g} s"
                ) from exc
            except (ConnectionException, ModbusIOException, OSError) as exc:
                await self.close()
                raise PlcUnavailable(f"{what}: connection to {self.where} lost ({exc})") from exc
        if response.isError():
            raise RequestRefused(int(getattr(response, "exception_code", 0)), what)
        return response

    async def read(self, table: Table, address: int, count: int) -> list[int]:
        what = f"read {table} 0x{address:04X}+{count}"
        unit = self.unit
        if table is Table.HOLDING:
            req: ModbusPDU = _ReadHolding127(address=address, count=count, dev_id=unit)
        elif table is Table.INPUT:
            req = _ReadInput127(address=address, count=count, dev_id=unit)
        else:
            fn = "read_coils" if table is Table.COIL else "read_discrete_inputs"
            r = await self._call(
                what, lambda c: getattr(c, fn)(address, count=count, device_id=unit)
            )
            return [1 if b else 0 for b in r.bits[:count]]
        r = await self._call(what, lambda c: c.execute(False, req))
        if len(r.registers) != count:
            raise PlcUnavailable(f"{what}: answer had {len(r.registers)} registers")
        return list(r.registers)

    async def write_registers(self, address: int, words: list[int]) -> None:
        await self._call(
            f"write 0x{address:04X}+{len(words)}",
            lambda c: c.write_registers(address, words, device_id=self.unit),
        )

    async def write_register(self, address: int, word: int) -> None:
        await self._call(
            f"write 0x{address:04X}", lambda c: c.write_register(address, word, device_id=self.unit)
        )

    async def write_coil(self, address: int, on: bool) -> None:
        await self._call(
            f"write coil {address}", lambda c: c.write_coil(address, on, device_id=self.unit)
        )
