"""The offline proposal document (``proposal.json``): what ``rl-agent offline`` writes and
``hmi-client write --from`` applies. Its writer and its checked reader, in one place.

What is written is checked where it is written: :func:`violations` holds the proposed tuning
again to the rules the proposal carries (its gain bounds, and its Ms limit on the model it
carries, Ms computed afresh here), so a file whose gains were raised by hand beyond them is
refused whatever else it says. The writer seals the document with the SHA-256 of its content
(``digest``); :func:`edited` tells a file changed since (by hand, or by another tool) from one
as ``rl-agent offline`` wrote it, and ``write --from`` says so before it asks."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

from hc900 import Tuning
from loopmath.sensitivity import frequencies, max_sensitivity

FORMAT = "tanklab-offline-proposal"
VERSION = 1
MS_POINTS = 1500  # the frequency grid the agent's Ms check uses (rl_agent.safety.ms)


class ProposalFileError(ValueError):
    """A file that is not a proposal this version reads, or one with a bad gain (named)."""


def digest(doc: dict[str, Any]) -> str:
    """The SHA-256 of the document's content (its keys sorted, the digest itself left out)."""
    body = {k: v for k, v in doc.items() if k != "digest"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write(doc: dict[str, Any], path: Path) -> None:
    """Write the proposal document (atomically), sealed with its ``digest``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sealed = {**doc, "digest": digest(doc)}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(sealed, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def edited(doc: dict[str, Any]) -> bool:
    """Has the document changed since it was written (its digest missing or not its own)?"""
    return doc.get("digest") != digest(doc)


def violations(doc: dict[str, Any]) -> list[str]:
    """What in the proposed tuning breaks the rules the proposal carries: a gain outside its
    bounds, or an Ms on the carried model above the limit (computed here, not read)."""
    p, rules, model = doc.get("proposed"), doc.get("rules"), doc.get("model")
    if p is None:
        return []
    if not isinstance(rules, dict) or not isinstance(model, dict):
        return ["the proposal carries no rules or no model to check it against"]
    out: list[str] = []
    bounds = rules.get("bounds") or {}
    for k in ("kp", "ki", "kd"):
        lo, hi = bounds.get(k, (0.0, math.inf))
        if not lo <= p[k] <= hi:
            out.append(f"proposed.{k} {p[k]:.5g} is outside the bounds {lo:g} .. {hi:g}")
    try:
        k_, tau, theta = (float(model[f]) for f in ("k_pct_per_pct", "tau_s", "theta_s"))
        tau2 = float(model.get("tau2_s", 0.0))
        max_ms = float(rules["max_ms"])
    except (KeyError, TypeError, ValueError):
        return [*out, "the proposal's model or Ms limit is not readable"]
    dt, tf = float(rules.get("dt_s", 1.0)), float(rules.get("tf", 0.1))
    ms = max_sensitivity(kp=p["kp"], ki=p["ki"], kd=p["kd"], k=k_, tau=tau, theta=theta,
                         tau2=tau2, dt=dt, tf=tf, w=frequencies(dt, n=MS_POINTS))  # fmt: skip
    if math.isinf(ms):
        out.append("the proposal's tuning is unstable on the proposal's model")
    elif not ms <= max_ms * (1 + 1e-6):
        out.append(f"Ms {ms:.2f} on the proposal's model is above its limit {max_ms:g}")
    return out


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


def proposed_gains(doc: dict[str, Any]) -> Tuning | None:
    """The whole tuning a proposal was judged as: its gains, its ktau (where the data had one)
    and the Tf of its rules."""
    p = doc.get("proposed")
    if p is None:
        return None
    law = {"ktau": p.get("ktau"), "tf": (doc.get("rules") or {}).get("tf")}
    return Tuning(kp=p["kp"], ki=p["ki"], kd=p["kd"],
                  **{k: float(v) for k, v in law.items() if isinstance(v, (int, float))})  # fmt: skip
