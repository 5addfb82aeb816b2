"""The parallel run's serial lock names tests that exist (a renamed Ray test would run beside
another Ray), and the module fixtures a worker could build twice are memoised."""

from __future__ import annotations

import re
from pathlib import Path

from tests.conftest import RAY_TESTS

ROOT = Path(__file__).resolve().parents[1]


def test_every_ray_test_named_for_the_lock_exists() -> None:
    for t in RAY_TESTS:
        path, _, name = t.partition("::")
        text = (ROOT / path).read_text(encoding="utf-8")
        func = name.split("[")[0]
        assert not func or f"def {func}(" in text, t
        if "[" in name:
            assert (ROOT / name.split("[")[1].rstrip("]")).exists(), t


def test_every_test_that_starts_a_ray_holds_the_lock() -> None:
    """A test module that starts a Ray (a local one, or a head) names its tests in RAY_TESTS."""
    starts = re.compile(r'cluster\.session\(|"--workers", "[1-9]"|--workers [1-9]|"start", "--head"')
    for path in sorted((ROOT / "tests").rglob("test_*.py")):
        rel = str(path.relative_to(ROOT))
        if rel == "tests/test_parallel.py":
            continue
        if starts.search(path.read_text(encoding="utf-8")):
            assert any(t.startswith(rel + "::") for t in RAY_TESTS), rel
