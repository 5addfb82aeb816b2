"""Modbus/TCP front end of the soft-PLC: the only module here that imports pymodbus.

The data path is pymodbus's own (``SimDevice`` blocks covering each mapped area, with an
``action`` hook that serves reads from the register image and hands writes to it for
validation). Where pymodbus answers differently from an HC900, a request class of ours takes
over, registered through ``custom_pdu``:

- FC03/FC04 accept 1..127 registers (the HC900's limit); otherwise exception 03 echoing the
  request's function code (pymodbus would answer 0x80/01, which strict masters reject).
- FC16 accepts 1..127 registers; FC05 takes FF00 on, 0000 off, FFFF release (= off here).
- FC08 answers sub-function 00 (loopback) only; FC17 answers the HC900's ID layout.
- Every other function code (15 and 43 included) is answered with exception 01.
- A request for another unit id than the configured one (or 0) gets exception 0B.
- With TLS (Modbus/TCP Security) a client's role comes from its certificate, and a write
  outside it gets exception 01 (``roles``); a client without a certificate from the CA gets
  no TLS session, so no Modbus answer.
- A PDU too short for its function's fields gets exception 03 with its function code; the
  framing of a connection (``_Hc900Connection``) is ours: every frame of a segment is
  answered, in order, and a bad MBAP header closes that connection only.

The request handler is the error boundary: a refused request is answered with its exception
code and nothing of it is applied; anything unexpected becomes exception 04 and the server keeps
serving.
"""

from __future__ import annotations

import asyncio
import functools
import inspect
import ssl
import struct
from collections import deque
from collections.abc import Callable
from typing import Any, ClassVar

import structlog
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusIOException
from pymodbus.pdu import ExceptionResponse, ModbusPDU
from pymodbus.pdu.bit_message import (
    ReadCoilsResponse,
    ReadDiscreteInputsResponse,
    WriteSingleCoilResponse,
)
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersResponse,
    ReadInputRegistersResponse,
    WriteMultipleRegistersResponse,
    WriteSingleRegisterResponse,
)
from pymodbus.server import ModbusTcpServer, ModbusTlsServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType as SimType
from pymodbus.simulator import SimData, SimDevice

from hc900 import RegisterMap, Table
from plc_emulator.errors import RequestRejected
from plc_emulator.image import RegisterImage
from plc_emulator.roles import Role, refusal, role_of, tags_written

log = structlog.get_logger("plc_emulator")

HC900_MAX_REGISTERS = 127  # Table 4-3: FC03, FC04 and FC16
HC900_MAX_BITS = 2040  # FC01/FC02
SUPPORTED = frozenset({1, 2, 3, 4, 5, 6, 8, 16, 17})
_FC_TABLE = {
    1: Table.COIL,
    2: Table.DISCRETE,
    3: Table.HOLDING,
    4: Table.INPUT,
    5: Table.COIL,
    6: Table.HOLDING,
    16: Table.HOLDING,
}


def _exc(fc: int, code: int) -> ExceptionResponse:
    return ExceptionResponse(fc, code)


# ----- pymodbus 3.16.1 and 3.16.3 alike ------------------------------------------------------
# 3.16.3, a patch release, renamed ModbusPDU's encode/decode to x_encode/x_decode (and dropped
# the base's defaults), made the decoder raise ModbusIOException where it returned None, and gave
# the handler's handle_request the PDU to answer instead of reading last_pdu. Our classes keep
# the old names and answer to both; the handler is called as the installed version wants.
_HANDLE_TAKES_PDU = "pdu" in inspect.signature(ServerRequestHandler.handle_request).parameters


class _Pdu(ModbusPDU):
    """Ours: ``decode``/``encode`` under both of pymodbus's spellings; by default a PDU with no
    fields to decode and no data to encode."""

    def decode(self, data: bytes) -> None:
        pass

    def encode(self) -> bytes:
        return b""

    def x_decode(self, data: bytes) -> None:
        self.decode(data)

    def x_encode(self) -> bytes:
        return self.encode()

    @classmethod
    def x_calculateRtuFrameSize(cls, data: bytes) -> int:  # noqa: N802 (pymodbus's name)
        return 0  # this server speaks Modbus/TCP (and TLS) only: nothing is framed as RTU


# ----- request classes ---------------------------------------------------------------------
class _Fields(_Pdu):
    """A request whose data is fixed fields: ``decode`` never raises; a PDU too short (or,
    for a fixed-size request, too long) for them is answered 03 with its function code."""

    _layout: ClassVar[str] = ">HH"
    _fixed: ClassVar[bool] = True

    def _fields(self, data: bytes) -> tuple[int, ...]:
        need = struct.calcsize(self._layout)
        self.malformed = len(data) < need or (self._fixed and len(data) != need)
        if len(data) < need:
            return (0,) * (len(self._layout) - 1)
        return struct.unpack(self._layout, data[:need])

    def _refuse_malformed(self) -> ModbusPDU | None:
        return _exc(self.function_code, ExcCodes.ILLEGAL_VALUE) if self.malformed else None


class _ReadRegisters(_Fields):
    """FC03 with the HC900's 127-register limit (FC04 subclasses it)."""

    function_code = 3
    response: type[ModbusPDU] = ReadHoldingRegistersResponse

    def decode(self, data: bytes) -> None:
        self.address, self.count = self._fields(data)

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        if (no := self._refuse_malformed()) is not None:
            return no
        if not 1 <= self.count <= HC900_MAX_REGISTERS:
            return _exc(self.function_code, ExcCodes.ILLEGAL_VALUE)
        values = await context.async_getValues(
            device_id, self.function_code, self.address, self.count
        )
        if isinstance(values, ExcCodes):
            return _exc(self.function_code, values)
        return self.response(registers=values, dev_id=device_id, transaction_id=self.transaction_id)


class _ReadInputRegisters(_ReadRegisters):
    function_code = 4
    response = ReadInputRegistersResponse


class _ReadBits(_Fields):
    function_code = 1
    response: type[ModbusPDU] = ReadCoilsResponse

    def decode(self, data: bytes) -> None:
        self.address, self.count = self._fields(data)

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        if (no := self._refuse_malformed()) is not None:
            return no
        if not 1 <= self.count <= HC900_MAX_BITS:
            return _exc(self.function_code, ExcCodes.ILLEGAL_VALUE)
        values = await context.async_getValues(
            device_id, self.function_code, self.address, self.count
        )
        if isinstance(values, ExcCodes):
            return _exc(self.function_code, values)
        return self.response(bits=values, dev_id=device_id, transaction_id=self.transaction_id)


class _ReadDiscreteInputs(_ReadBits):
    function_code = 2
    response = ReadDiscreteInputsResponse


class _WriteCoil(_Fields):
    function_code = 5
    # FF00 on, 0000 off, FFFF releases a forced output (here: back to off)
    _VALUES: ClassVar[dict[int, bool]] = {0xFF00: True, 0x0000: False, 0xFFFF: False}

    def decode(self, data: bytes) -> None:
        self.address, self.raw = self._fields(data)

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        if (no := self._refuse_malformed()) is not None:
            return no
        if self.raw not in self._VALUES:
            return _exc(self.function_code, ExcCodes.ILLEGAL_VALUE)
        bit = self._VALUES[self.raw]
        if rc := await context.async_setValues(device_id, self.function_code, self.address, [bit]):
            return _exc(self.function_code, rc)
        return WriteSingleCoilResponse(
            address=self.address, bits=[bit], dev_id=device_id, transaction_id=self.transaction_id
        )


class _WriteRegister(_Fields):
    function_code = 6

    def decode(self, data: bytes) -> None:
        self.address, value = self._fields(data)
        self.registers = [value]

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        if (no := self._refuse_malformed()) is not None:
            return no
        if rc := await context.async_setValues(
            device_id, self.function_code, self.address, list(self.registers)
        ):
            return _exc(self.function_code, rc)
        return WriteSingleRegisterResponse(
            address=self.address,
            registers=list(self.registers),
            dev_id=device_id,
            transaction_id=self.transaction_id,
        )


class _WriteRegisters(_Fields):
    function_code = 16
    _layout = ">HHB"
    _fixed = False

    def decode(self, data: bytes) -> None:
        self.address, self.count, self.byte_count = self._fields(data)
        payload = data[5:]
        self.payload_ok = not self.malformed and len(payload) == self.byte_count == 2 * self.count
        self.registers = [
            int.from_bytes(payload[i : i + 2], "big") for i in range(0, len(payload) - 1, 2)
        ]

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        if not 1 <= self.count <= HC900_MAX_REGISTERS or not self.payload_ok:
            return _exc(self.function_code, ExcCodes.ILLEGAL_VALUE)
        if rc := await context.async_setValues(
            device_id, self.function_code, self.address, list(self.registers)
        ):
            return _exc(self.function_code, rc)
        return WriteMultipleRegistersResponse(
            address=self.address,
            count=self.count,
            dev_id=device_id,
            transaction_id=self.transaction_id,
        )


class _Diagnostics(_Pdu):
    """FC08: the HC900 offers loopback (sub-function 00) only."""

    function_code = 8

    def decode(self, data: bytes) -> None:
        self.data = bytes(data)

    def encode(self) -> bytes:
        return self.data

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        if len(self.data) < 2:  # no sub-function: a truncated request
            return _exc(self.function_code, ExcCodes.ILLEGAL_VALUE)
        if self.data[:2] != b"\x00\x00":
            return _exc(self.function_code, ExcCodes.ILLEGAL_FUNCTION)
        echo = _Diagnostics(dev_id=device_id, transaction_id=self.transaction_id)
        echo.data = self.data
        return echo


class _Raw(_Pdu):
    """A response whose data bytes are prepared in full."""

    def __init__(self, function_code: int, payload: bytes, **kw: Any) -> None:
        super().__init__(**kw)
        self.function_code = function_code
        self.payload = payload

    def encode(self) -> bytes:
        return self.payload


def hc900_id_payload(regmap: RegisterMap, *, description: str = "HC900 C50 2.000") -> bytes:
    """FC17 response data as an HC900 sends it: ID 95h (C50), run FFh, 16 ASCII characters,
    model 00, class 00 (fixed-address mappable), then 5-byte records of what is mapped."""

    def count(prefix: str, table: Table) -> int:
        return sum(1 for t in regmap if t.name.startswith(prefix) and t.table is table)

    var_area = next((a for a in regmap.areas if a.name == "variables"), None)
    n_vars = sum(
        1 for t in regmap if var_area is not None and var_area.contains(t.table, t.address, t.words)
    )
    records = [
        (0x04, 0x0040, 2),  # control loops
        (0x06, 0x18C0, n_vars),  # variables
        (0x00, 0x1800, count("ai.", Table.HOLDING)),  # analog inputs (FC03)
        (0x13, 0x07D0, count("ai_in.", Table.INPUT)),  # analog inputs via 3x registers
        (0x03, 0x0000, len(regmap.in_table(Table.COIL))),  # digital outputs
        (0x02, 0x0000, len(regmap.in_table(Table.DISCRETE))),  # digital inputs
    ]
    text = description.encode("ascii")[:16].ljust(16, b"\x00")
    body = bytes([0x95, 0xFF]) + text + bytes([0x00, 0x00, len(records)])
    for kind, start, n in records:
        body += struct.pack(">BHH", kind, start, n)
    return bytes([len(body)]) + body


def _report_id_class(payload: bytes) -> type[ModbusPDU]:
    class _ReportId(_Pdu):
        function_code = 17  # no fields: _Pdu's decode takes nothing

        async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
            return _Raw(17, payload, dev_id=device_id, transaction_id=self.transaction_id)

    return _ReportId


@functools.cache  # one class per function code, not one per request
def _illegal_function_class(fc: int) -> type[ModbusPDU]:
    async def datastore_update(self: ModbusPDU, context: Any, device_id: int) -> ModbusPDU:
        return _exc(fc, ExcCodes.ILLEGAL_FUNCTION)

    return type(
        f"_Unsupported{fc:02X}",
        (_Pdu,),
        {"function_code": fc, "datastore_update": datastore_update},  # _Pdu decodes nothing
    )


class _WrongUnit(_Pdu):
    """Stands in for a request addressed to another unit id."""

    def __init__(self, original: ModbusPDU) -> None:
        super().__init__(dev_id=original.dev_id, transaction_id=original.transaction_id)
        self.function_code = original.function_code

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        return _exc(self.function_code, ExcCodes.GATEWAY_NO_RESPONSE)


# ----- connections ---------------------------------------------------------------------------
MBAP = struct.Struct(">HHHB")  # transaction id, protocol id (0), length, unit
MAX_PENDING = 32  # requests a client may pipeline before the server stops reading from it


class _Hc900Connection(ServerRequestHandler):
    """One client connection, framed as an HC900 frames it.

    pymodbus's handler takes one frame per TCP segment (a second pipelined frame waits for
    more data), keeps a frame it cannot decode in its buffer for good when the protocol id is
    not 0, answers an undecodable PDU with function code 0x80, and clears its buffer
    silently past 264 bytes. This one takes every complete frame of a segment in order and
    answers each, one at a time, with its own function code:

    - a PDU too short for its function's fields: exception 03 (``_Fields``);
    - function code 0 or 0x80 and above: exception 01;
    - a bad MBAP header (protocol id not 0, a length outside 2..254): the connection is
      closed, as the stream can no longer be framed; the server goes on serving others.

    Requests queue per connection (at most ``MAX_PENDING``; past that the server stops
    reading, and TCP holds the client back) and are answered in the order they came.
    """

    def __init__(self, owner: Any, *args: Any) -> None:
        super().__init__(owner, *args)  # type: ignore[no-untyped-call]
        self.regmap: RegisterMap = owner.regmap
        self._before: Callable[[], object] = owner.before_request
        self.role: Role = Role.engineer  # plain Modbus/TCP: no roles, as an HC900
        self.subject = ""
        self.max_buffer_size = 1 << 20  # one read's worth: callback_data takes all of it
        self._partial = b""
        self._pending: deque[ModbusPDU] = deque()
        self._worker: asyncio.Task[None] | None = None
        self._paused = False

    def _decode(self, pdu: bytes) -> ModbusPDU:
        fc = pdu[0]
        if fc == 0 or fc >= 0x80:
            return _illegal_function_class(fc)()
        try:
            decoded: ModbusPDU | None = self.server.decoder.decode(pdu)
        except ModbusIOException:  # 3.16.3's way of saying what 3.16.1 says with None
            decoded = None
        if decoded is None:  # a class of ours raised: answer, never drop
            return _malformed_class(fc)()
        return decoded

    def callback_data(self, data: bytes, addr: tuple[Any, ...] | None = None) -> int:
        # Everything is taken, and the start of a frame kept here: pymodbus empties its own
        # receive buffer whenever it sends, which would drop a frame's first half.
        self._before()  # a scan that is due runs before this burst is even decoded
        buf, used = self._partial + data, 0
        while len(buf) - used >= MBAP.size + 1:
            tid, proto, length, unit = MBAP.unpack_from(buf, used)
            if proto != 0 or not 2 <= length <= 254:
                log.warning(
                    "modbus_bad_header", protocol_id=proto, length=length, action="disconnect"
                )
                self._partial = b""
                self.close()
                return len(data)
            end = used + 6 + length
            if len(buf) < end:
                break
            pdu = self._decode(buf[used + MBAP.size : end])
            pdu.dev_id, pdu.transaction_id = unit, tid
            self._pending.append(self.trace_pdu(False, pdu))
            used = end
        self._partial = buf[used:]  # under one frame (260 bytes)
        if self._pending and self._worker is None:
            self._worker = asyncio.get_running_loop().create_task(self._answer())
        if len(self._pending) >= MAX_PENDING and not self._paused:
            self._pause(True)
        return len(data)

    def _pause(self, on: bool) -> None:
        transport = self.transport
        if isinstance(transport, asyncio.ReadTransport) and not transport.is_closing():
            (transport.pause_reading if on else transport.resume_reading)()
            self._paused = on

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        ssl_object = transport.get_extra_info("ssl_object")
        if ssl_object is None:
            return
        der = ssl_object.getpeercert(binary_form=True)  # the handshake required one
        role, self.subject, text = role_of(der)
        if role is None:
            log.warning("tls_client_without_role", subject=self.subject, role=text, given="viewer")
        self.role = role or Role.viewer
        log.info("tls_client", subject=self.subject, role=self.role.name)

    def _refusal(self, pdu: ModbusPDU) -> ModbusPDU | None:
        """Exception 01 for a write outside this client's role (nothing is applied)."""
        if self.role is Role.engineer or pdu.function_code not in (5, 6, 16):
            return None
        if isinstance(pdu, _WrongUnit):
            return None  # answered 0B: it is not for this PLC
        if isinstance(pdu, _Fields) and pdu.malformed:
            return None  # answered 03 as to anyone
        table = Table.COIL if pdu.function_code == 5 else Table.HOLDING
        count = int(getattr(pdu, "count", 1)) if pdu.function_code == 16 else 1
        address = int(getattr(pdu, "address", 0))
        tags = tags_written(self.regmap, table, address, count)
        if (why := refusal(self.role, tags)) is None:
            return None
        log.warning(
            "write_refused_by_role",
            subject=self.subject,
            role=self.role.name,
            function_code=pdu.function_code,
            address=f"0x{address:04X}",
            tags=tags,
            reason=why,
        )
        return _exc(pdu.function_code, ExcCodes.ILLEGAL_FUNCTION)

    async def _answer(self) -> None:
        try:
            while self._pending:
                self._before()  # a scan that is due runs first (ScanEngine.scan_due)
                pdu = self.last_pdu = self._pending.popleft()
                self.last_addr = None
                if (no := self._refusal(pdu)) is not None:
                    no.dev_id, no.transaction_id = pdu.dev_id, pdu.transaction_id
                    self.server_send(no, None)  # type: ignore[no-untyped-call]
                else:  # pymodbus's error boundary: exception 04 if anything breaks
                    handle: Any = self.handle_request  # its signature is the version's
                    await (handle(pdu, None) if _HANDLE_TAKES_PDU else handle())
                if self._paused and len(self._pending) < MAX_PENDING // 2:
                    self._pause(False)
        finally:
            self._worker = None

    def callback_disconnected(self, exc: Exception | None) -> None:
        self._pending.clear()
        if self._worker is not None:
            self._worker.cancel()
        super().callback_disconnected(exc)


class _Hc900TcpServer(ModbusTcpServer):
    regmap: RegisterMap
    before_request: Callable[[], object]

    def callback_new_connection(self) -> _Hc900Connection:
        return _Hc900Connection(self, self.trace_packet, self.trace_pdu, self.trace_connect)


class _Hc900TlsServer(ModbusTlsServer):
    """Modbus/TCP Security: the same framing and answers inside TLS, with roles."""

    regmap: RegisterMap
    before_request: Callable[[], object]

    def callback_new_connection(self) -> _Hc900Connection:
        return _Hc900Connection(self, self.trace_packet, self.trace_pdu, self.trace_connect)


@functools.cache  # one class per function code, not one per request
def _malformed_class(fc: int) -> type[ModbusPDU]:
    async def datastore_update(self: ModbusPDU, context: Any, device_id: int) -> ModbusPDU:
        return _exc(fc, ExcCodes.ILLEGAL_VALUE)

    return type(f"_Malformed{fc:02X}", (_Pdu,), {"function_code": fc,
                "datastore_update": datastore_update})  # fmt: skip


# ----- the data path -----------------------------------------------------------------------
def _blocks(
    regmap: RegisterMap,
) -> tuple[list[SimData], list[SimData], list[SimData], list[SimData]]:
    def regs(table: Table) -> list[SimData]:
        return [
            SimData(a.start, count=a.end - a.start + 1, datatype=SimType.REGISTERS)
            for a in sorted(regmap.areas, key=lambda a: a.start)
            if a.table is table
        ]

    def bits(table: Table) -> list[SimData]:
        # Bit areas are whole registers of 16 bits in pymodbus's block mode.
        return [
            SimData(a.start // 16, count=(a.end // 16) - (a.start // 16) + 1, datatype=SimType.BITS)
            for a in sorted(regmap.areas, key=lambda a: a.start)
            if a.table is table
        ]

    return bits(Table.COIL), bits(Table.DISCRETE), regs(Table.HOLDING), regs(Table.INPUT)


def make_action(image: RegisterImage) -> Callable[..., Any]:
    """The SimDevice hook: serve reads from the image, hand writes to it."""

    async def action(
        fc: int,
        start: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        table = _FC_TABLE[fc]
        try:
            if table in (Table.COIL, Table.DISCRETE):
                # pymodbus hands bit blocks over as packed 16-bit registers.
                first = (address // 16) * 16
                if values is not None:
                    image.write(table, address, [1 if b else 0 for b in values])
                bits = image.read(table, first, count * 16)
                for r in range(count):
                    word = 0
                    for k in range(16):
                        if bits[16 * r + k]:
                            word |= 1 << k
                    registers[address // 16 - start + r] = word
                return None
            if values is not None:
                image.write(table, address, [int(v) for v in values], single=fc == 6)
                return None
            registers[address - start : address - start + count] = image.read(table, address, count)
            return None
        except RequestRejected as exc:
            log.warning(
                "write_rejected" if values is not None else "read_rejected",
                function_code=fc,
                address=f"0x{address:04X}",
                count=count,
                exception_code=int(exc.code),
                reason=exc.reason,
                tag=exc.tag,
            )
            return ExcCodes(int(exc.code))

    return action


class ModbusFrontEnd:
    """A pymodbus TCP server answering like an HC900 from a register image."""

    def __init__(
        self,
        image: RegisterImage,
        *,
        host: str,
        port: int,
        unit: int,
        sslctx: ssl.SSLContext | None = None,
        before_request: Callable[[], object] = lambda: None,
    ) -> None:
        self.image = image
        self.sslctx = sslctx
        self.before_request = before_request  # the scan's priority over requests
        self.host = host
        self.requested_port = port
        self.unit = unit
        self._server: ModbusTcpServer | None = None

    def _trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        if not sending and pdu.dev_id not in (0, self.unit):
            return _WrongUnit(pdu)
        return pdu

    async def start(self) -> int:
        """Listen; return the bound port (useful with port 0)."""
        device = SimDevice(id=0, simdata=_blocks(self.image.map), action=make_action(self.image))
        custom: list[type[ModbusPDU]] = [
            _ReadRegisters,
            _ReadInputRegisters,
            _ReadBits,
            _ReadDiscreteInputs,
            _WriteCoil,
            _WriteRegister,
            _WriteRegisters,
            _Diagnostics,
            _report_id_class(hc900_id_payload(self.image.map)),
        ]
        custom += [_illegal_function_class(fc) for fc in range(1, 128) if fc not in SUPPORTED]
        server: _Hc900TcpServer | _Hc900TlsServer
        if self.sslctx is None:
            server = _Hc900TcpServer(
                device,
                address=(self.host, self.requested_port),
                custom_pdu=custom,
                trace_pdu=self._trace_pdu,
            )
        else:
            server = _Hc900TlsServer(
                device,
                address=(self.host, self.requested_port),
                sslctx=self.sslctx,
                custom_pdu=custom,
                trace_pdu=self._trace_pdu,
            )
        server.regmap = self.image.map
        server.before_request = self.before_request
        await server.serve_forever(background=True)
        self._server = server
        return self.port

    @property
    def port(self) -> int:
        if self._server is None or self._server.transport is None:
            raise RuntimeError("server not started")
        listener = self._server.transport  # pymodbus keeps the asyncio.Server it listens with
        assert isinstance(listener, asyncio.Server)
        return int(listener.sockets[0].getsockname()[1])

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.shutdown()  # type: ignore[no-untyped-call]
            self._server = None
