"""The parallel run's grouping names tests that exist (a renamed test would run beside a Ray)."""

from __future__ import annotations

import re
from pathlib import Path

from tests.conftest import MODULE_FIXTURES, RAY_TESTS

ROOT = Path(__file__).resolve().parents[1]


def test_every_ray_test_named_for_the_serial_group_exists() -> None:
    for t in RAY_TESTS:
        path, _, name = t.partition("::")
        text = (ROOT / path).read_text(encoding="utf-8")
        func = name.split("[")[0]
        assert not func or f"def {func}(" in text, t
        if "[" in name:
            assert name.split("[")[1].rstrip("]") and (ROOT / name.split("[")[1].rstrip("]")).exists(), t


def test_the_modules_kept_together_are_those_with_module_fixtures() -> None:
    """A module (or session) fixture elsewhere would be built once per worker that runs one of
    its tests: list its module in MODULE_FIXTURES (or RAY_TESTS)."""
    grouped = {t.partition("::")[0] for t in RAY_TESTS} | set(MODULE_FIXTURES)
    for path in sorted((ROOT / "tests").rglob("test_*.py")):
        if re.search(r'@pytest\.fixture\([^)]*scope="module"', path.read_text(encoding="utf-8")):
            assert str(path.relative_to(ROOT)) in grouped, path
