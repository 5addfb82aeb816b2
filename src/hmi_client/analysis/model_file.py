"""The step test's model file (model.json): its one writer and its one reader.

``hmi-client step-test`` writes it; ``hmi-client tune simc --from`` reads its FOPDT model and
``rl-agent train --model`` its second-lag one. The layout::

    {"K": ..., "tau": ..., "theta": ..., "rms": ..., "r2": ...,        # the FOPDT model
     "second_lag": {"K": ..., "tau": ..., "tau2": ..., "theta": ..., "rms": ..., "r2": ...}}

The FOPDT keys stay at the top, so a file written by hand (or by an older step test) with only
``K``, ``tau`` and ``theta`` is still read, with no second-lag model.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from loopmath.fopdt import StepFit

SECOND_LAG = "second_lag"


class ModelFileError(ValueError):
    """A model file that cannot be read, or lacks a model; the message says what is wrong."""


def models_doc(fopdt: StepFit, sopdt: StepFit | None) -> dict[str, Any]:
    """What :func:`write_models` writes."""
    doc: dict[str, Any] = fopdt.as_dict()
    if sopdt is not None:
        doc[SECOND_LAG] = sopdt.as_dict()
    return doc


def write_models(path: Path, fopdt: StepFit, sopdt: StepFit | None) -> dict[str, Any]:
    """Write the models to ``path``; returns the document written."""
    doc = models_doc(fopdt, sopdt)
    path.write_text(json.dumps(doc, indent=2), encoding="utf-8")
    return doc


def _number(d: dict[str, Any], key: str, where: str) -> float:
    if key not in d:
        raise ModelFileError(f"no {key!r} in {where}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ModelFileError(f"{where}'s {key!r} is {v!r}, not a finite number")
    return float(v)


def _optional(d: dict[str, Any], key: str) -> float:
    v = d.get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def read_models(
    path: Path, *, pv_span: float = 100.0, units: str = "%"
) -> tuple[StepFit, StepFit | None]:
    """The FOPDT model in ``path``, and its second-lag model if it has one (ModelFileError
    saying what is missing or wrong otherwise; a value a model cannot take, named). Its K is in
    the PV's units per % of output: ``pv_span`` and ``units`` say what the PV's are (the map's
    range of the loop the file was made on)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelFileError(str(exc)) from exc
    if not isinstance(doc, dict):
        raise ModelFileError(f"a JSON object was expected, not {type(doc).__name__}")
    law = {"pv_span": pv_span, "units": units}
    fopdt = _fit(doc, ("K", "tau", "theta"), "it", law)
    lag = doc.get(SECOND_LAG)
    if lag is None:
        return fopdt, None
    if not isinstance(lag, dict):
        raise ModelFileError(f"{SECOND_LAG!r} is {lag!r}, not an object")
    return fopdt, _fit(lag, ("K", "tau", "tau2", "theta"), SECOND_LAG, law)


def _fit(d: dict[str, Any], keys: tuple[str, ...], where: str, pv: dict[str, Any]) -> StepFit:
    """One model of the file, its values checked as a model's are (tau > 0, theta >= 0)."""
    values = {k.lower(): _number(d, k, where) for k in keys}
    try:
        return StepFit(**values, rms=_optional(d, "rms"), r2=_optional(d, "r2"),
                       second_lag="tau2" in keys, **pv)  # fmt: skip
    except ValidationError as exc:
        e = exc.errors()[0]
        raise ModelFileError(f"{where}'s {e['loc'][0]!r} is {e['input']!r}: {e['msg']}") from None
