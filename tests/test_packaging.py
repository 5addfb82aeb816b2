"""The package's metadata as an install records it."""

from __future__ import annotations

from importlib.metadata import metadata


def test_the_license_is_an_spdx_expression() -> None:
    """PEP 639's ``License-Expression`` (setuptools drops the ``{text = ...}`` table form)."""
    meta = metadata("tanklab")
    assert meta["License-Expression"] == "MIT"
    assert not any(c.startswith("License ::") for c in meta.get_all("Classifier") or [])
