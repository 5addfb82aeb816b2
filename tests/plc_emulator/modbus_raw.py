"""A few lines of raw Modbus/TCP, to send what well-behaved client libraries refuse to send."""

from __future__ import annotations

import socket
import struct


class RawModbus:
    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.tid = 0

    def request(self, pdu: bytes, unit: int = 1) -> bytes:
        """Send one PDU, return the response PDU (function code first)."""
        self.tid = (self.tid + 1) & 0xFFFF
        self.sock.sendall(struct.pack(">HHHB", self.tid, 0, len(pdu) + 1, unit) + pdu)
        head = self._recv(7)
        tid, proto, length, r_unit = struct.unpack(">HHHB", head)
        assert (tid, proto, r_unit) == (self.tid, 0, unit), "MBAP header not echoed"
        return self._recv(length - 1)

    def _recv(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("server closed the connection")
            buf += chunk
        return buf

    def read(self, fc: int, address: int, count: int, unit: int = 1) -> bytes:
        return self.request(struct.pack(">BHH", fc, address, count), unit)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> RawModbus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def words(resp: bytes) -> list[int]:
    """Registers of a read response."""
    n = resp[1]
    return [int.from_bytes(resp[2 + i : 4 + i], "big") for i in range(0, n, 2)]
