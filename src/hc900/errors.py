"""Errors of the device profile.

HC900Error (ValueError)
├── MapError          a register map (built-in or custom file) is inconsistent
├── TagNotFound       (also KeyError) no tag of that name in the map
└── ValueOutOfRange   a value outside the tag's range, NaN or inf
"""

from __future__ import annotations


class HC900Error(ValueError):
    """Base of every error raised by the hc900 package."""


class MapError(HC900Error):
    """A register map is inconsistent: overlapping tags, unknown area, bad range."""


class TagNotFound(HC900Error, KeyError):
    """No tag of that name in the register map."""

    def __init__(self, name: str, *, suggestions: list[str] | None = None) -> None:
        hint = f"; did you mean {', '.join(suggestions)}?" if suggestions else ""
        super().__init__(f"no tag named {name!r} in the register map{hint}")
        self.name = name

    def __str__(self) -> str:
        return str(self.args[0])


class ValueOutOfRange(HC900Error):
    """A value that the tag does not accept."""

    def __init__(self, tag: str, value: float, lo: float, hi: float, unit: str) -> None:
        unit_txt = f" {unit}" if unit else ""
        super().__init__(f"{tag}: {value!r} is outside {lo:g}..{hi:g}{unit_txt}")
        self.tag = tag
        self.value = value
        self.lo = lo
        self.hi = hi
