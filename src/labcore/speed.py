"""The emulator's speed, one type for every configuration and CLI that takes it: plant seconds
per wall second (a positive number), or ``"max"``, as fast as the machine goes."""

from __future__ import annotations

import argparse
import math
from typing import Annotated, Literal

from pydantic import BeforeValidator

MESSAGE = "must be max or a positive number of plant seconds per wall second"


def parse(value: object) -> float | Literal["max"]:
    """``"max"`` or a positive finite float, from a flag's text, a TOML value or a number."""
    if value == "max":
        return "max"
    if isinstance(value, bool):
        raise ValueError(MESSAGE)
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{value!r}: {MESSAGE}") from None
    if not (x > 0 and math.isfinite(x)):
        raise ValueError(f"{value!r}: {MESSAGE}")
    return x


Speed = Annotated[float | Literal["max"], BeforeValidator(parse)]


def arg(text: str) -> float | Literal["max"]:
    """``type=`` for an argparse ``--speed``."""
    try:
        return parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def text(speed: float | str) -> str:
    """As a flag takes it: ``max`` or ``50``."""
    return "max" if speed == "max" else f"{float(speed):g}"
