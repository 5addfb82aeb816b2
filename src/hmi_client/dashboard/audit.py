"""The dashboard's audit log: one JSON line per write request, accepted or refused.

    {"time": "2026-12-14T05:01:02.345678+00:00", "client": "127.0.0.1:53211",
     "origin": "http://127.0.0.1:8080", "tags": ["loop1.wsp"], "old": {"loop1.wsp": 60.0}, "new": {"loop1.wsp": 62.5},
     "outcome": "written", "status": 200, "reason": ""}

``outcome`` is ``written`` or ``refused``; ``status`` is the HTTP answer; ``reason`` says why a
request was refused. ``old`` is what the PLC held just before an accepted write, and the
dashboard's latest poll for a refused one (no request is sent to the PLC on behalf of a
request that was refused). Each line is flushed when written, so a crash loses none.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO


@dataclass(frozen=True)
class AuditEntry:
    client: str
    new: dict[str, float]
    old: dict[str, float | None]
    outcome: str
    status: int
    reason: str = ""
    origin: str | None = None

    def as_json(self) -> str:
        def num(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else x

        return json.dumps(
            {
                "time": datetime.now(UTC).isoformat(),
                "client": self.client,
                "origin": self.origin,
                "tags": sorted(self.new),
                "old": {k: num(v) for k, v in sorted(self.old.items())},
                "new": {k: num(v) for k, v in sorted(self.new.items())},
                "outcome": self.outcome,
                "status": self.status,
                "reason": self.reason,
            }
        )


class AuditLog:
    """Append-only JSON lines at ``path`` (its directory is created)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] | None = open(path, "a", encoding="utf-8")  # noqa: SIM115 - close()

    def record(self, entry: AuditEntry) -> None:
        if self._file is None:
            raise RuntimeError(f"the audit log {self.path} is closed")
        self._file.write(entry.as_json() + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def read_audit(path: Path) -> list[dict[str, object]]:
    """Every entry of an audit log, oldest first."""
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
