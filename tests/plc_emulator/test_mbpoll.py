"""Interop with a real, strict Modbus master: mbpoll (C, libmodbus), from Debian."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from typing import Any

import pytest

pytestmark = pytest.mark.interop

MBPOLL = shutil.which("mbpoll")
if MBPOLL is None:
    if os.environ.get("CI"):
        raise RuntimeError(
            "mbpoll is missing: `make test` installs it (scripts/install-system-deps.sh)"
        )
    pytest.skip("mbpoll not installed (run `make system-deps`)", allow_module_level=True)


def mbpoll(port: int, *args: str) -> subprocess.CompletedProcess[str]:
    assert MBPOLL is not None
    return subprocess.run(
        [MBPOLL, "-m", "tcp", "-p", str(port), "-o", "2", "-1", *args, "127.0.0.1"],
        capture_output=True,
        text=True,
        timeout=20,
        check=False,
        stdin=subprocess.DEVNULL,
    )


def mbpoll_write(port: int, *args: str, value: str) -> subprocess.CompletedProcess[str]:
    """mbpoll writing ``value`` (FC16 for floats); it polls once when given values."""
    assert MBPOLL is not None
    return subprocess.run(
        [MBPOLL, "-m", "tcp", "-p", str(port), "-o", "2", *args, "127.0.0.1", value],
        capture_output=True, text=True, timeout=20, check=False, stdin=subprocess.DEVNULL,
    )  # fmt: skip


def values(out: str) -> dict[int, float]:
    return {int(m[1]): float(m[2]) for m in re.finditer(r"^\[(\d+)\]:\s+(\S+)", out, re.M)}


@pytest.mark.parametrize(("fmt", "flags"), [("FP_B", ["-B"]), ("FP_LB", [])])
def test_mbpoll_reads_pv_and_writes_the_setpoint(
    start_plc: Any, fmt: str, flags: list[str]
) -> None:
    # mbpoll's float word orders: -B is ABCD (FP B), its default is CDAB (FP LB).
    plc = start_plc(float_format=fmt)
    r = mbpoll(plc.port, "-a", "1", "-r", "65", "-c", "1", "-t", "4:float", *flags)
    assert r.returncode == 0, r.stderr
    assert values(r.stdout)[65] == pytest.approx(60.0, abs=0.05)  # loop 1 PV, register 65
    w = mbpoll_write(plc.port, "-a", "1", "-r", "69", "-t", "4:float", *flags, value="62.5")
    assert w.returncode == 0 and "Written 1 references" in w.stdout, w.stdout + w.stderr
    assert plc.value("loop1.wsp") == 62.5
    r = mbpoll(plc.port, "-a", "1", "-r", "69", "-c", "1", "-t", "4:float", *flags)
    assert values(r.stdout)[69] == 62.5


def test_mbpoll_understands_the_exceptions(start_plc: Any) -> None:
    plc = start_plc()
    r = mbpoll(plc.port, "-a", "1", "-r", "513", "-c", "2")  # 0x0200: outside every area
    assert "Illegal data address" in r.stdout + r.stderr
    w = mbpoll_write(plc.port, "-a", "1", "-r", "77", "-t", "4:float", "-B", value="5000")
    assert "Illegal data value" in w.stdout + w.stderr
    assert plc.value("loop1.gain") == pytest.approx(4.0)
    r = mbpoll(plc.port, "-a", "1", "-r", "65", "-c", "8", "-t", "4:float", "-B")  # still serving
    assert r.returncode == 0 and len(values(r.stdout)) == 8


def test_mbpoll_reads_coils_and_inputs(start_plc: Any) -> None:
    plc = start_plc()
    r = mbpoll(plc.port, "-a", "1", "-r", "1", "-c", "2", "-t", "0")
    assert values(r.stdout) == {1: 1.0, 2: 0.0}
    r = mbpoll(plc.port, "-a", "1", "-r", "2001", "-c", "4", "-t", "3:float", "-B")
    assert values(r.stdout)[2001] == pytest.approx(60.0, abs=0.05)
