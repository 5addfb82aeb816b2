"""TLS for Modbus/TCP Security, both ends: the one place that builds an ``ssl.SSLContext``.

Modbus/TCP Security (Modbus.org, 2018) is Modbus/TCP's ADU inside TLS 1.2 or later, on port
802, with certificates on both sides: the server requires a client certificate signed by
its CA, and the client checks the server's against its own CA and host name. The role a
client has is in its certificate (``plc_emulator.roles``).

Both configurations (``[plc]`` and ``[hmi]``) carry the same three fields, ``tls_cert``,
``tls_key`` and ``tls_ca``, from :class:`TlsSettings`: all three or none, and 802 the default
port when they are set.
"""

from __future__ import annotations

import ssl
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Self

from pydantic import BaseModel, Field, model_validator

from labcore.config import ConfigInvalid

TLS_PORT = 802
TLS_FIELDS = ("tls_cert", "tls_key", "tls_ca")


def tls_files(values: Mapping[str, Any]) -> tuple[Path, Path, Path] | None:
    """(cert, key, ca) when all three are set and are files, None when none is set;
    ValueError naming the field otherwise."""
    given = {k: values.get(k) for k in TLS_FIELDS}
    if not any(given.values()):
        return None
    missing = [k for k, v in given.items() if not v]
    if missing:
        raise ValueError(f"TLS needs tls_cert, tls_key and tls_ca; {', '.join(missing)} missing")
    cert, key, ca = (Path(str(given[k])) for k in TLS_FIELDS)
    for what, path in zip(TLS_FIELDS, (cert, key, ca), strict=True):
        if not path.is_file():
            raise ValueError(f"{what}: {path} is not a file")
    return cert, key, ca


class TlsSettings(BaseModel):
    """The TLS fields of a configuration with a ``port``: all three or none; with them, a
    port not given is 802."""

    tls_cert: Path | None = Field(
        default=None, description="Modbus/TCP Security: this end's certificate (PEM); port 802"
    )
    tls_key: Path | None = Field(default=None, description="its private key (PEM)")
    tls_ca: Path | None = Field(
        default=None, description="CA that signs the other end's certificate (PEM)"
    )

    @model_validator(mode="before")
    @classmethod
    def _tls_port(cls, data: Any) -> Any:
        if (
            isinstance(data, dict)
            and data.get("port") is None
            and any(data.get(k) for k in TLS_FIELDS)
        ):
            data = {**data, "port": TLS_PORT}
        return data

    @model_validator(mode="after")
    def _tls_complete(self) -> Self:
        tls_files(self.__dict__)
        return self

    @property
    def tls(self) -> tuple[Path, Path, Path] | None:
        """(cert, key, ca) when this end speaks Modbus/TCP Security."""
        return tls_files(self.__dict__)


def _load(ctx: ssl.SSLContext, cert: Path, key: Path, ca: Path) -> ssl.SSLContext:
    """``ctx`` with our certificate and the CA loaded; ``ConfigInvalid`` naming the field
    whose file is not what it should be (a PEM certificate, its key, a CA)."""
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigInvalid("tls_cert", f"cannot load {cert} with key {key}: {exc}") from exc
    try:
        ctx.load_verify_locations(cafile=ca)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigInvalid("tls_ca", f"cannot load {ca}: {exc}") from exc
    return ctx


def server_context(cert: Path, key: Path, ca: Path) -> ssl.SSLContext:
    """The PLC's side: TLS 1.2+, and a client certificate signed by ``ca`` is required."""
    ctx = _load(ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER), cert, key, ca)
    ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx


def client_context(cert: Path, key: Path, ca: Path) -> ssl.SSLContext:
    """The HMI's side: TLS 1.2+, the server's certificate and host name checked against
    ``ca``, and our certificate shown to it."""
    ctx = _load(ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT), cert, key, ca)
    ctx.check_hostname = True
    ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx
