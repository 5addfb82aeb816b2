"""`tanklab lab` as a user runs it: separate processes on loopback, a summary, clean stops."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

from hmi_client.data import read_rows
from tests.tanklab.helpers import TANKLAB, run_tanklab

LAB = [*TANKLAB, "lab"]


def run_lab(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return run_tanklab("lab", *args, timeout=timeout)


def test_lab_trains_and_summarises(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    r = run_lab(
        "--speed",
        "400",
        "--episodes",
        "2",
        "--hold-s",
        "40",
        "--eval-hold-s",
        "40",
        "--out",
        str(out),
        "--http-port",
        "0",
    )
    assert r.returncode == 0, r.stderr
    assert re.search(r"dashboard http://127\.0\.0\.1:\d+/\?token=[\w-]{16,};", r.stderr)
    s = json.loads((out / "summary.json").read_text())
    assert s["episodes"] == 2
    assert set(s["initial"]) == set(s["tuned"]) == {"kp", "ki", "kd", "ktau"}
    assert s["tuned"] != s["initial"]
    assert set(s["metrics"]) == {"initial", "tuned", "simc_tc20"}
    assert s["metrics"]["simc_tc20"]["iae"] > 0
    for key in ("data", "logs", "gains_history", "summary", "evaluation"):
        assert Path(s["paths"][key]).exists(), key
    assert "tuned gains" in r.stderr and "simc_tc20" in r.stderr
    # every flag reaches the lab: the evaluation ran 40-s steps (--eval-hold-s 40)
    rows = read_rows(out / "evaluation" / "tuned")
    assert sum(1 for r in rows if r.episode == 1) == 40
    figs = s["paths"]["figures"]
    assert set(figs) == {"training_heatmap", "gains", "learning_curve", "evaluation"}
    for path in figs.values():
        assert Path(path).read_bytes()[:4] == b"\x89PNG", path
    assert f"figures {out / 'figures'}" in r.stderr


def test_sigterm_stops_every_part(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    p = subprocess.Popen(
        [*LAB, "--speed", "20", "--episodes", "50", "--out", str(out), "--http-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    from hmi_client import data

    deadline = time.monotonic() + 90  # the HMI records once the agent has answered its hello
    while time.monotonic() < deadline and (
        not (out / "data").exists() or len(data.read_rows(out / "data")) <= 5
    ):
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    # no part is left running
    for log in (out / "logs").glob("*.log"):
        name = log.stem
        assert name in {"plc", "dashboard", "agent", "hmi"}
    leftover = subprocess.run(
        ["pgrep", "-f", str(out)], capture_output=True, text=True, check=False
    )
    assert leftover.stdout.strip() == "", leftover.stdout
    assert len(data.read_rows(out / "data")) > 5  # what was recorded is readable


def test_a_part_that_dies_is_named(tmp_path: Path) -> None:
    with socket.socket() as s:  # the emulator's port is taken: the PLC cannot start
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = run_lab(
            "--plc-port", str(port), "--out", str(tmp_path / "lab"), "--http-port", "0", timeout=60
        )
    assert r.returncode == 1
    assert "plc" in r.stderr and "cannot listen" in r.stderr


def test_bad_flag(tmp_path: Path) -> None:
    r = run_lab("--episodes", "0", "--out", str(tmp_path))
    assert r.returncode == 2 and "lab.episodes" in r.stderr
    assert os.listdir(tmp_path) == []
