from __future__ import annotations

from pathlib import Path

from hc900 import builtin_map
from hc900.docs import render_markdown

DOC = Path(__file__).resolve().parents[2] / "docs" / "reference" / "registers.md"


def test_generated_register_page_is_up_to_date() -> None:
    assert DOC.read_text(encoding="utf-8") == render_markdown(builtin_map()), (
        "docs/reference/registers.md is stale: run `make docs`"
    )


def test_page_lists_every_tag() -> None:
    page = render_markdown(builtin_map())
    for tag in builtin_map():
        assert f"`{tag.name}`" in page
