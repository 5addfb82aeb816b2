"""Connection settings: the ``[hmi]`` section of lab.toml, env ``TANKLAB_HMI_*``, CLI flags."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

from hc900 import FloatFormat
from labcore.tls import TlsSettings


class PlcConnection(TlsSettings):
    """Where the PLC is and how to talk to it (over TLS with ``TlsSettings``' three files)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field(default="127.0.0.1", description="PLC host name or IP address")
    port: int = Field(
        default=5020,
        ge=1,
        le=65535,
        description="Modbus/TCP port (an HC900: 502; with TLS the default is 802)",
    )
    unit: int = Field(default=1, ge=0, le=255, description="Modbus unit id")
    float_format: FloatFormat = Field(default=FloatFormat.FP_B, description="32-bit word order")
    map_file: Path | None = Field(default=None, description="custom register map (TOML/JSON)")
    timeout_s: float = Field(default=2.0, gt=0, le=60, description="answer timeout per request, s")
    retries: int = Field(default=3, ge=0, le=100, description="reconnect attempts per request")
    backoff_s: float = Field(
        default=0.2, ge=0, le=30, description="first reconnect delay, s (doubles)"
    )
    backoff_max_s: float = Field(
        default=5.0, ge=0, le=300, description="longest reconnect delay, s"
    )
    max_registers: int = Field(
        default=127, ge=1, le=127, description="registers per read request (HC900: 127)"
    )
    max_gap: int = Field(
        default=32, ge=0, le=127, description="unused registers a batched read may span, words"
    )
    real_hc900: bool = Field(
        default=False,
        description="target is a real HC900: rates below 0.1 min are rounded to 0 (with a warning)",
    )
    read_only: bool = Field(default=False, description="refuse every write (dry run)")


class DashboardConfig(BaseModel):
    """The ``[dashboard]`` section of lab.toml (env ``TANKLAB_DASHBOARD_*``), then flags."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    http_host: str = Field(default="127.0.0.1", description="address the web page listens on")
    http_port: int = Field(default=8080, ge=0, le=65535, description="its port (0 = any free)")
    poll_hz: float = Field(default=5.0, gt=0, le=100, description="PLC poll rate, Hz")
    token: str | None = Field(
        default=None,
        min_length=16,
        description="the token writes need (and reads, off loopback); unset: a random one per run",
    )
    private_reads: bool = Field(
        default=False,
        description="reads need the token on loopback too (a machine other users log in to)",
    )
    audit_log: Path = Field(
        default=Path("dashboard-audit.jsonl"), description="JSON lines, one per write request"
    )
    allowed_origins: tuple[str, ...] = Field(
        default=(),
        description="origins besides the dashboard's own that may write (a proxy's https://...)",
    )

    @field_validator("token", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if v == "" else v  # TANKLAB_DASHBOARD_TOKEN= (compose's empty default)
