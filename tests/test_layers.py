"""The packages import downwards only, and pymodbus stays behind one adapter module per side."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
ALLOWED = {  # package -> project packages it may import
    "labcore": set(),
    "hc900": set(),
    "loopmath": {"hc900"},
    "twotank": {"hc900", "loopmath"},
    "plc_emulator": {"hc900", "labcore", "loopmath", "twotank"},
    "hmi_client": {"hc900", "labcore", "loopmath"},
    "rl_agent": {"hc900", "labcore", "loopmath", "twotank", "hmi_client"},
    "tanklab": {
        "hc900",
        "labcore",
        "loopmath",
        "twotank",
        "hmi_client",
        "rl_agent",
        "plc_emulator",
    },
}
PYMODBUS_ADAPTERS = {"plc_emulator/modbus_server.py", "hmi_client/modbus_client.py"}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


FILES = sorted(SRC.rglob("*.py"))


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(SRC)) for p in FILES])
def test_imports_point_down(path: Path) -> None:
    pkg = path.relative_to(SRC).parts[0]
    used = imports(path)
    project = used & set(ALLOWED)
    assert project - {pkg} <= ALLOWED[pkg], (
        f"{pkg} may not import {sorted(project - {pkg} - ALLOWED[pkg])}"
    )
    rel = str(path.relative_to(SRC))
    if "pymodbus" in used:
        assert rel in PYMODBUS_ADAPTERS, f"{rel} imports pymodbus outside the adapters"
    if pkg == "rl_agent":
        assert "plc_emulator" not in used and "pymodbus" not in used
