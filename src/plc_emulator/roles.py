"""Modbus/TCP Security roles: who may write what, from the client certificate's role.

The Modbus.org *MODBUS/TCP Security* specification carries a client's role in its X.509
certificate, as the extension ``1.3.6.1.4.1.50316.802.1`` holding a UTF8String, and leaves
the rules of each role to the device. The soft-PLC's rules:

- ``viewer`` reads everything and writes nothing;
- ``operator`` also writes setpoints (``*.wsp``, ``*.rsp``), auto/manual (``*.auto``) and
  outputs (``*.out``), as at a faceplate;
- ``engineer`` also writes gains, limits, and every other tag that is RW (the HMI's training
  schedule and the agent need this role).

A certificate without the extension, or with a role not listed here, gets the viewer's rights
(and a warning in the log). A write outside the role is answered with exception 01 (illegal
function: this client may not use the function there) and changes nothing.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

from hc900 import RegisterMap, Table

ROLE_OID = "1.3.6.1.4.1.50316.802.1"
OPERATOR_SUFFIXES = (".wsp", ".rsp", ".auto", ".out")


class Role(enum.IntEnum):
    viewer = 0
    operator = 1
    engineer = 2

    @classmethod
    def parse(cls, text: str | None) -> Role | None:
        """The role named ``text`` (case and spaces ignored), or None."""
        if text is None:
            return None
        return cls.__members__.get(text.strip().lower())


def needs(tag_name: str) -> Role:
    """The least role that may write the tag."""
    return Role.operator if tag_name.endswith(OPERATOR_SUFFIXES) else Role.engineer


def tags_written(regmap: RegisterMap, table: Table, address: int, count: int) -> list[str]:
    """The names of the tags a write of ``count`` words (or bits) at ``address`` touches."""
    names: list[str] = []
    for a in range(address, min(address + max(count, 1), 0x10000)):
        hit = regmap.at(table, a)
        if hit is not None and hit[0].name not in names:
            names.append(hit[0].name)
    return names


def refusal(role: Role, tags: Iterable[str]) -> str | None:
    """Why ``role`` may not write ``tags``, or None when it may."""
    if role is Role.viewer:
        return "the viewer role writes nothing"
    beyond = [t for t in tags if needs(t) > role]
    if beyond:
        return f"{', '.join(beyond)} need(s) the {needs(beyond[0]).name} role"
    return None


def der_utf8(value: bytes) -> str:
    """The text of a DER-encoded UTF8String (tag 0x0C), as the role extension holds it.

    Raises ValueError for anything else (another type, a bad length, bytes left over)."""
    if len(value) < 2 or value[0] != 0x0C:
        raise ValueError("the role is not a UTF8String")
    n, pos = value[1], 2
    if n & 0x80:  # long form: the next n & 0x7F bytes are the length
        k = n & 0x7F
        if not 1 <= k <= 2 or len(value) < 2 + k:
            raise ValueError("bad DER length in the role")
        n, pos = int.from_bytes(value[2 : 2 + k], "big"), 2 + k
    if len(value) != pos + n:
        raise ValueError("the role's DER length does not match its bytes")
    return value[pos:].decode("utf-8")


def role_of(cert_der: bytes) -> tuple[Role | None, str, str | None]:
    """(role or None, subject, the role text as given) of a client certificate in DER."""
    from cryptography import x509

    cert = x509.load_der_x509_certificate(cert_der)
    subject = cert.subject.rfc4514_string()
    try:
        ext = cert.extensions.get_extension_for_oid(x509.ObjectIdentifier(ROLE_OID))
    except x509.ExtensionNotFound:
        return None, subject, None
    raw = ext.value.value if isinstance(ext.value, x509.UnrecognizedExtension) else b""
    try:
        text = der_utf8(raw)
    except (ValueError, UnicodeDecodeError):
        return None, subject, raw.hex()
    return Role.parse(text), subject, text
