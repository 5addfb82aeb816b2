"""Who may use the dashboard: the pure rules, applied by the server to every API request.

- **Writes** need ``Authorization: Bearer TOKEN`` (401 without it), an ``Origin`` that is the
  dashboard's own or one the config allows (403: a page on another site cannot drive the
  pump through the operator's browser), a body of ``application/json`` (415: the content
  types a cross-site form may send without asking are refused) and a dashboard that is not
  read-only (403).
- **Reads** (tags, state, the event stream) are open when the dashboard listens on a loopback
  address only (unless ``private_reads``); bound to any other address they need the token too, as a header or as
  ``?token=`` (an ``EventSource`` cannot set headers).
- The page and its static files are always served: they hold no process data, and the page
  needs to load to pick the token up from its URL.

The token is compared in constant time. A request that fails a rule is answered with the
rule's status and changes nothing.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Refusal:
    status: int
    reason: str


def new_token() -> str:
    """A random token for one dashboard run (192 bits, URL-safe)."""
    return secrets.token_urlsafe(24)


def is_loopback(host: str) -> bool:
    """True for an address only this machine can reach (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Access:
    token: str
    open_reads: bool = True
    read_only: bool = False
    origins: frozenset[str] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        if len(self.token) < 16:
            raise ValueError("the dashboard token must have at least 16 characters")

    @classmethod
    def for_bind(
        cls,
        token: str,
        host: str,
        *,
        read_only: bool = False,
        private_reads: bool = False,
        origins: Iterable[str] = (),
    ) -> Access:
        return cls(
            token=token,
            open_reads=is_loopback(host) and not private_reads,
            read_only=read_only,
            origins=frozenset(o.rstrip("/") for o in origins),
        )

    def _token_ok(self, given: str | None) -> bool:
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    @staticmethod
    def bearer(headers: Mapping[str, str]) -> str | None:
        scheme, _, value = headers.get("authorization", "").partition(" ")
        return value.strip() if scheme.lower() == "bearer" and value.strip() else None

    def check_read(self, headers: Mapping[str, str], query: Mapping[str, str]) -> Refusal | None:
        if self.open_reads:
            return None
        if self._token_ok(self.bearer(headers)) or self._token_ok(query.get("token")):
            return None
        return Refusal(401, "this dashboard needs its token: open the URL it printed at start")

    def check_write(self, headers: Mapping[str, str], scheme: str) -> Refusal | None:
        """``headers`` with lower-case names (Starlette's are); ``scheme`` of the request URL."""
        if not self._token_ok(self.bearer(headers)):
            return Refusal(401, "a write needs the dashboard's token (Authorization: Bearer ...)")
        origin = headers.get("origin")
        if origin is not None:  # browsers always send it on a POST; other clients may not
            own = f"{scheme}://{headers.get('host', '')}"
            if origin.rstrip("/") != own and origin.rstrip("/") not in self.origins:
                return Refusal(403, f"writes from origin {origin!r} are not allowed")
        ctype = headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return Refusal(415, "a write's body must be application/json")
        if self.read_only:
            return Refusal(403, "this dashboard is read-only")
        return None
