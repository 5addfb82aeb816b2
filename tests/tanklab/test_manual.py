"""The manual's generated reference pages: fresh, complete, and failing when stale."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from tanklab import manual

REFERENCE = Path(__file__).resolve().parents[2] / "docs" / "reference"


@pytest.mark.parametrize("name", sorted(manual.pages()))
def test_generated_page_is_up_to_date(name: str) -> None:
    assert (REFERENCE / name).read_text(encoding="utf-8") == manual.pages()[name], (
        f"docs/reference/{name} is stale: run `make docs`"
    )


def _leaves(p: argparse.ArgumentParser, name: str) -> list[tuple[str, argparse.ArgumentParser]]:
    subs = manual._subparsers(p)
    if not subs:
        return [(name, p)]
    return [leaf for s, q in subs.items() for leaf in _leaves(q, f"{name} {s}")]


def test_cli_page_has_every_command_and_every_flag() -> None:
    page = manual.cli_page()
    n = 0
    for prog, build in manual.CLIS.items():
        for name, p in _leaves(build(), prog):
            assert f"\n### {name}\n" in page, name
            section = page.split(f"\n### {name}\n", 1)[1].split("\n### ", 1)[0]
            for a in p._actions:
                for flag in a.option_strings:
                    if flag not in ("-h", "--help") and a.help != argparse.SUPPRESS:
                        assert f"`{flag}" in section, (name, flag)
                        n += 1
    assert n > 200  # every command's flags, not a few


def test_config_page_has_every_field_with_its_variable() -> None:
    page = manual.config_page()
    for s in manual.SECTIONS:
        section = page.split(f"\n## [{s.name}]\n", 1)[1].split("\n## [", 1)[0]
        for field in s.model.model_fields:
            assert f"| `{field}" in section, (s.name, field)
    assert "| `level.kp` | float | `4` | > 0 |" in page  # nested, with its default and range
    assert "`TANKLAB_PLC_LEVEL__KP`" in page


def test_a_stale_page_is_found_and_rewritten(tmp_path: Path) -> None:
    assert {p.name for p in manual.check(tmp_path)} == set(manual.pages())  # none written yet
    manual.write(tmp_path)
    assert manual.check(tmp_path) == []
    cli = tmp_path / "cli.md"
    cli.write_text(cli.read_text(encoding="utf-8").replace("--speed", "--velocity"), "utf-8")
    assert manual.check(tmp_path) == [cli]
    assert manual.main([str(tmp_path), "--check"]) == 1
    assert manual.main([str(tmp_path)]) == 0
    assert manual.main([str(tmp_path), "--check"]) == 0
