"""Errors of the HMI client. Every failure names the tag and the cause.

HmiError (Exception)
├── TagError (ValueError)        bad tag name, value out of range, write to a read-only tag:
│                                refused before anything is sent
├── OutputInUse (FileExistsError)  a new run's output directory holds a previous run's data:
│                                refused before anything is sent
└── PlcError                     the PLC did not do what was asked
    ├── PlcUnavailable (ConnectionError)   no connection after the configured retries
    ├── PlcTimeout (TimeoutError)          no answer within the timeout
    └── RequestRefused                     a Modbus exception response; ``.code`` holds it
"""

from __future__ import annotations

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    6: "server device busy",
    11: "gateway target device failed to respond",
}


class HmiError(Exception):
    """Base of the HMI client's errors."""


class TagError(HmiError, ValueError):
    """A request refused by the client itself: nothing was sent to the PLC."""


class OutputInUse(HmiError, FileExistsError):
    """A new run asked to record where a previous run's data is: its samples and events would
    mix with the old ones (every reader takes a directory's files together). Refused before
    anything is sent; continue that run (``--resume``) or record elsewhere."""


class ProcedureError(HmiError):
    """A procedure on the plant (a step test, a relay test) ran but could not give its result
    (no fit, no limit cycle): the PLC was written to, and left as the procedure restores it."""


class PlcError(HmiError):
    """The PLC (or the way to it) failed a request."""

    def __init__(self, message: str, *, tags: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.tags = tags

    def __reduce__(self) -> tuple[object, ...]:
        # pickled as built (keywords and all): it crosses process boundaries (a benchmark's
        # worker, a Ray task), where Exception's own pickling would call __init__(message)
        return (_rebuild, (type(self), self.__dict__, str(self)))


def _rebuild(cls: type[PlcError], state: dict[str, object], message: str) -> PlcError:
    err = cls.__new__(cls)
    Exception.__init__(err, message)
    err.__dict__.update(state)
    return err


class PlcUnavailable(PlcError, ConnectionError):
    """No connection to the PLC."""


class PlcRestarted(PlcError):
    """The PLC restarted under a running schedule (its scan counter went back): what was in
    progress is cut, and a resumed run (``--resume``) discards it and runs it again."""


class PlcTimeout(PlcError, TimeoutError):
    """The PLC did not answer in time."""


class RequestRefused(PlcError):
    """The PLC answered with a Modbus exception."""

    def __init__(self, code: int, what: str, *, tags: tuple[str, ...] = ()) -> None:
        name = EXCEPTION_NAMES.get(code, "exception")
        super().__init__(f"{what}: PLC refused with exception {code:02d} ({name})", tags=tags)
        self.code = code
