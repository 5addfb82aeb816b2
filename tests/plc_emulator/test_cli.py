from __future__ import annotations

import json
import os
import resource
import signal
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from hc900 import builtin_map
from plc_emulator.cli import main


def test_registers_json_lists_every_tag(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["registers", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == len(builtin_map())
    assert set(rows[0]) == {
        "name",
        "address",
        "table",
        "type",
        "access",
        "unit",
        "range",
        "description",
    }
    pv = next(r for r in rows if r["name"] == "loop1.pv")
    assert (pv["address"], pv["table"], pv["type"], pv["access"]) == (64, "holding", "float32", "R")


def test_registers_markdown_is_the_docs_page(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["registers", "--markdown"]) == 0
    doc = Path(__file__).resolve().parents[2] / "docs" / "reference" / "registers.md"
    assert capsys.readouterr().out == doc.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["serve", "--speed", "fast"], "--speed"),
        (["serve", "--speed", "-2"], "--speed"),
        (["serve", "--port", "x"], "--port"),
        (["serve", "--float-format", "ABCD"], "--float-format"),
        (["serve", "--scan-ms", "0"], "plc.scan_ms"),
        (["serve", "--port", "70000"], "plc.port"),
        (["serve", "--unit", "0"], "plc.unit"),
        (["serve", "--bogus"], "--bogus"),
        (["serve", "--realtime", "100"], "plc.realtime"),
        (["serve", "--realtime", "5", "--speed", "max"], "realtime: a PLC at speed max"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_flags_exit_2_naming_the_field(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_bad_config_file_names_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "lab.toml"
    cfg.write_text(
        "[plc]\nscan_ms = 100\n[plc.level]\nkp = -1\nki = 0\nkd = 0\ndt_s = 1\n", encoding="utf-8"
    )
    assert main(["serve", "--config", str(cfg)]) == 2
    assert "plc.level.kp" in capsys.readouterr().err
    cfg.write_text("[plc]\nlevel = { kp = 4, ki = 0.1, kd = 0, dt_s = 0.15 }\n", encoding="utf-8")
    assert main(["serve", "--config", str(cfg)]) == 2
    assert "whole number of scans" in capsys.readouterr().err
    assert main(["serve", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_bad_environment_names_the_field(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("TANKLAB_PLC_SCAN_MS", "often")
    assert main(["serve"]) == 2
    assert "plc.scan_ms" in capsys.readouterr().err


def test_bad_map_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = tmp_path / "map.toml"
    m.write_text('[[tag]]\nname = "loop1.gain"\naddress = 64\n', encoding="utf-8")
    assert main(["serve", "--map", str(m)]) == 2
    assert "overlap" in capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_stops_cleanly_on_signals(plc_process: Any, sig: int) -> None:
    plc = plc_process("--speed", "5")
    with socket.create_connection(("127.0.0.1", plc.port), timeout=5):
        pass
    assert plc.stop(sig) == 0
    events = [json.loads(line)["event"] for line in plc.log().splitlines() if line.startswith("{")]
    assert events[0] == "plc_started" or "plc_started" in events
    assert events[-1] == "plc_stopped"


def test_port_in_use_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["serve", "--port", str(port), "--log-level", "error"]) == 1
    assert "cannot listen" in capsys.readouterr().err


def test_a_speed_the_machine_cannot_keep_still_serves_clients(plc_process: Any) -> None:
    """At 100,000x a 100 ms scan is due every microsecond: the PLC falls behind, counts
    overruns, and must still answer (it once starved its server at 400x on a slow machine)."""
    import asyncio
    import time

    from hmi_client.config import PlcConnection
    from hmi_client.tags import TagClient

    plc = plc_process("--speed", "100000")

    async def two_reads() -> tuple[float, float]:
        async with TagClient(PlcConnection(port=plc.port, timeout_s=2.0)) as c:
            t1 = (await c.read("plant.time_s"))["plant.time_s"]
            await asyncio.sleep(0.5)
            t2 = (await c.read("plant.time_s"))["plant.time_s"]
            return t1, t2

    t0 = time.monotonic()
    t1, t2 = asyncio.run(asyncio.wait_for(two_reads(), timeout=30))
    assert t2 > t1  # the plant runs on between the answers
    assert time.monotonic() - t0 < 20


ROOT_ONLY = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here")


@ROOT_ONLY
def test_realtime_scan_runs_under_sched_fifo_and_serves(plc_process: Any) -> None:
    plc = plc_process("--speed", "50", "--realtime", "10")
    assert os.sched_getscheduler(plc.proc.pid) == os.SCHED_FIFO
    assert os.sched_getparam(plc.proc.pid).sched_priority == 10
    with socket.create_connection(("127.0.0.1", plc.port), timeout=5):
        pass
    assert plc.stop(signal.SIGTERM) == 0
    events = [json.loads(line) for line in plc.log().splitlines() if line.startswith("{")]
    assert {"event": "realtime", "policy": "SCHED_FIFO", "priority": 10}.items() <= next(
        e for e in events if e["event"] == "realtime"
    ).items()


def test_realtime_without_the_privilege_is_refused_naming_the_field() -> None:
    """Without CAP_SYS_NICE and with no real-time rlimit (root drops the capability with
    util-linux's setpriv for this) the OS says no: exit 2, a message naming plc.realtime, and
    no server."""
    import shutil
    import subprocess
    import sys

    drop_caps: list[str] = []
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("root, and no setpriv to drop CAP_SYS_NICE with")
        drop_caps = [setpriv, "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"]

    def no_rtprio() -> None:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))

    r = subprocess.run(
        [*drop_caps, sys.executable, "-m", "plc_emulator.cli", "serve", "--port", "0",
         "--speed", "5", "--realtime", "10", "--log-level", "error"],
        capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
        preexec_fn=no_rtprio, check=False,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "plc.realtime: SCHED_FIFO needs root or CAP_SYS_NICE" in r.stderr


def test_each_overrun_is_marked_in_the_trace_marker_file(plc_process: Any, tmp_path: Any) -> None:
    """At 100,000x the PLC overruns all the time: each overrun it counts is one line in the
    --trace-marker file, numbered, with how late the scan was."""
    import re

    marks = tmp_path / "marks"
    plc = plc_process("--speed", "100000", "--trace-marker", str(marks), "--log-json")
    with socket.create_connection(("127.0.0.1", plc.port), timeout=5):
        pass
    time.sleep(0.3)
    assert plc.stop(signal.SIGTERM) == 0
    stopped = [json.loads(line) for line in plc.log().splitlines() if line.startswith("{")][-1]
    assert stopped["event"] == "plc_stopped" and stopped["overruns"] > 0
    lines = marks.read_text().splitlines()
    assert len(lines) == stopped["overruns"]
    for n, line in enumerate(lines, start=1):
        m = re.fullmatch(r"tanklab overrun (\d+) late_ms=(\d+\.\d{3})", line)
        assert m is not None and int(m[1]) == n and float(m[2]) > 0


def test_a_trace_marker_that_cannot_be_written_is_a_config_error(
    tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "no-such-dir" / "marks"
    assert main(["serve", "--port", "0", "--trace-marker", str(bad), "--log-level", "error"]) == 2
    err = capsys.readouterr().err
    assert "plc.trace_marker" in err and str(bad) in err
    assert not bad.parent.exists()


def test_a_plc_that_cannot_listen_leaves_no_trace_marker_open(tmp_path: Any) -> None:
    """A failed start (the port taken) closes the marker file it opened: none of this process's
    descriptors points at it afterwards."""
    import asyncio

    from plc_emulator.config import EmulatorConfig
    from plc_emulator.plc import SoftPlc

    marks = tmp_path / "marks"

    def open_on_marks() -> int:
        fds = Path("/proc/self/fd")
        return sum(1 for fd in fds.iterdir() if os.path.realpath(fd) == str(marks))

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = EmulatorConfig(host="127.0.0.1", port=taken.getsockname()[1], trace_marker=marks)
        plc = SoftPlc(cfg)
        assert open_on_marks() == 1
        with pytest.raises(RuntimeError, match="listen"):  # pymodbus's word for EADDRINUSE
            asyncio.run(plc.start())
    assert open_on_marks() == 0
