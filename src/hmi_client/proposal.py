"""The offline proposal document (``proposal.json``): what ``rl-agent offline`` writes and
``hmi-client write --from`` applies. Its writer and its checked reader, in one place."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from hc900 import PidGains

FORMAT = "tanklab-offline-proposal"
VERSION = 1


class ProposalFileError(ValueError):
    """A file that is not a proposal this version reads, or one with a bad gain (named)."""


def write(doc: dict[str, Any], path: Path) -> None:
    """Write the proposal document (atomically)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def read(path: Path) -> dict[str, Any]:
    """A proposal document, checked (ProposalFileError naming what is wrong)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ProposalFileError(f"{path}: cannot read: {e.strerror}") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ProposalFileError(f"{path}: not JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ProposalFileError(f"{path}: not a tanklab offline proposal (format {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise ProposalFileError(
            f"{path}: proposal version {doc.get('version')!r}; this tanklab reads {VERSION}"
        )
    p = doc.get("proposed")
    if p is not None:
        if not isinstance(p, dict):
            raise ProposalFileError(f"{path}: proposed: not an object")
        for k in ("kp", "ki", "kd"):
            v = p.get(k)
            ok = isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 and (k != "kp" or v > 0)
            if not ok:
                raise ProposalFileError(f"{path}: proposed.{k}: {v!r} is not a valid gain")
    return doc


def proposed_gains(doc: dict[str, Any]) -> PidGains | None:
    p = doc.get("proposed")
    return None if p is None else PidGains(kp=p["kp"], ki=p["ki"], kd=p["kd"])
