"""Errors of the soft-PLC.

EmulatorError (Exception)
├── ConfigError (ValueError)   a bad configuration value; names the field
└── RequestRejected            a Modbus request the PLC refuses; carries the exception code
"""

from __future__ import annotations

import enum


class ExceptionCode(enum.IntEnum):
    """Modbus exception codes the HC900 answers with (Table 5-1)."""

    ILLEGAL_FUNCTION = 0x01
    ILLEGAL_ADDRESS = 0x02
    ILLEGAL_VALUE = 0x03
    DEVICE_FAILURE = 0x04
    GATEWAY_NO_RESPONSE = 0x0B


class EmulatorError(Exception):
    """Base of the soft-PLC's errors."""


class ConfigError(EmulatorError, ValueError):
    """A configuration value the emulator cannot run with."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class RequestRejected(EmulatorError):
    """A request refused with a Modbus exception; nothing of it was applied."""

    def __init__(self, code: ExceptionCode, reason: str, *, tag: str | None = None) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason
        self.tag = tag
