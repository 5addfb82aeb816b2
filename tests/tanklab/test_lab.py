"""`tanklab lab` as a user runs it: separate processes on loopback, a summary, clean stops."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from hmi_client.data import read_rows
from tanklab import outdir
from tanklab.parts import realtime_allowed
from tests.tanklab.helpers import TANKLAB, run_tanklab

LAB = [*TANKLAB, "lab"]


def run_lab(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return run_tanklab("lab", *args, timeout=timeout)


def test_lab_trains_and_summarises(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    r = run_lab(
        "--speed",
        "max",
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
    assert "(speed max)" in r.stderr  # --speed max, as every command with --speed takes it
    assert re.search(r"episode +1/2: .* training IAE +[\d.]+ cm\*s", r.stderr), r.stderr
    # every flag reaches the lab: the evaluation ran 40-s steps (--eval-hold-s 40)
    rows = read_rows(out / "evaluation" / "tuned")
    assert sum(1 for r in rows if r.episode == 1) == 40
    figs = s["paths"]["figures"]
    assert set(figs) == {"training_heatmap", "gains", "learning_curve", "evaluation"}
    for path in figs.values():
        assert Path(path).read_bytes()[:4] == b"\x89PNG", path
    assert f"figures {out / 'figures'}" in r.stderr
    # all it wrote is what a new run in --out would replace; without --overwrite it refuses
    assert {p.name for p in out.iterdir()} <= set(outdir.LAB)
    before = {str(p): p.stat().st_mtime_ns for p in out.rglob("*")}
    again = run_lab("--episodes", "2", "--out", str(out), "--http-port", "0", timeout=60)
    assert again.returncode == 2, again.stderr
    assert f"out: {out} holds a previous run (data, logs, evaluation" in again.stderr
    assert "--overwrite" in again.stderr
    assert {str(p): p.stat().st_mtime_ns for p in out.rglob("*")} == before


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
    # with two or more CPUs the soft-PLC has one of its own, and no other part runs on it
    parts = json.loads((out / "parts.json").read_text(encoding="utf-8"))
    cpus = {name: os.sched_getaffinity(int(part["pid"])) for name, part in parts.items()}
    cpus["lab"] = os.sched_getaffinity(p.pid)
    mine = sorted(os.sched_getaffinity(0))
    if len(mine) >= 2:
        (own,) = cpus["plc"]  # one CPU, the others' complement
        assert own in mine, cpus
        assert all(c == set(mine) - {own} for n, c in cpus.items() if n != "plc"), cpus
    # and where the OS allows it (root here) its scan runs under SCHED_FIFO, the others not
    policy = {name: os.sched_getscheduler(int(part["pid"])) for name, part in parts.items()}
    fifo = os.SCHED_FIFO if realtime_allowed(50) else os.SCHED_OTHER
    assert policy["plc"] == fifo, policy
    assert all(v == os.SCHED_OTHER for n, v in policy.items() if n != "plc"), policy
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    # no part is left running
    for log in (out / "logs").glob("*.log"):
        name = log.stem
        assert name in {"plc", "dashboard", "agent", "hmi"}
    assert_no_part_left(out)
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
    r = run_lab("--speed", "0", "--out", str(tmp_path))
    assert r.returncode == 2 and "--speed" in r.stderr and "must be max or a positive" in r.stderr
    assert os.listdir(tmp_path) == []


def assert_no_part_left(out: Path) -> None:
    """No process of the lab in ``out`` is still running."""
    leftover = subprocess.run(
        ["pgrep", "-f", str(out)], capture_output=True, text=True, check=False
    )
    assert leftover.stdout.strip() == "", leftover.stdout


def _wait(what: str, check: Callable[[], bool], p: subprocess.Popen[str], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if p.poll() is not None:
            raise AssertionError(f"the lab ended ({p.returncode}) waiting for {what}")
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_the_lab_survives_kill_9_of_each_part(tmp_path: Path) -> None:
    """kill -9 of the agent, then the HMI (mid-episode), then the PLC (mid-episode), in one run:
    each comes back, and the run ends with exactly the episodes asked for, each learned from,
    counted and listed once."""
    from hmi_client import data
    from rl_agent.history import read_history

    out, n = tmp_path / "lab", 6
    p = subprocess.Popen(
        [*LAB, "--speed", "50", "--episodes", str(n), "--hold-s", "100", "--no-evaluate",
         "--out", str(out), "--http-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    history = out / "data" / "agent" / "gains.csv"

    def learned() -> int:
        return len(read_history(history)) if history.exists() else 0

    def pid(name: str) -> int:
        return int(json.loads((out / "parts.json").read_text())[name]["pid"])

    def restarted(name: str) -> bool:
        return bool(json.loads((out / "parts.json").read_text())[name]["restarts"])

    def mid_episode() -> bool:
        events = data.read_events(out / "data") if (out / "data" / "events.jsonl").exists() else []
        kinds = [e["event"] for e in events if e["event"] in ("episode_start", "episode_end")]
        return bool(kinds) and kinds[-1] == "episode_start"

    try:
        _wait("the first episode learned", lambda: learned() >= 1, p, 120)
        os.kill(pid("agent"), signal.SIGKILL)
        _wait("the agent back", lambda: restarted("agent"), p, 30)
        _wait("episode 2 learned, and the next running",
              lambda: learned() >= 2 and mid_episode(), p, 120)  # fmt: skip
        os.kill(pid("hmi"), signal.SIGKILL)
        _wait("the HMI back", lambda: restarted("hmi"), p, 30)
        _wait("episode 4 learned, and the next running",
              lambda: learned() >= 4 and mid_episode(), p, 120)  # fmt: skip
        os.kill(pid("plc"), signal.SIGKILL)
        _, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=30)
    assert p.returncode == 0, err
    for name in ("agent", "hmi", "plc"):  # which part, and why
        assert f"tanklab: {name} was killed by SIGKILL; restarting it (1 of 3)" in err, err
    s = json.loads((out / "summary.json").read_text())
    assert s["episodes"] == n and s["restarts"]["plc"] == 1
    assert 1 <= s["restarts"]["agent"] <= 3 and 1 <= s["restarts"]["hmi"] <= 3
    rows = read_history(history)
    assert len(rows) == n and len({r.episode for r in rows}) == n  # each episode's gains once
    events = data.read_events(out / "data")
    ended = [e["episode"] for e in events if e["event"] == "episode_end" and e.get("training")]
    assert len(ended) == len(set(ended)) == n  # counted once, exactly the episodes asked for
    assert [r.episode for r in rows] == ended  # each learned from once, in order
    discarded = {e["episode"] for e in events if e["event"] == "episode_discarded"}
    assert len(discarded) >= 2 and not discarded & set(ended)  # the cut ones: never counted
    started = [e["episode"] for e in events if e["event"] == "episode_start"]
    assert set(started) == set(ended) | discarded  # and nothing else went missing
    recorded = data.read_rows(out / "data")
    assert max(r.plc_run for r in recorded) == 1  # the PLC's restart is a new plc_run
    assert any(r.has(data.FLAG_RESTART) for r in recorded)
    assert_no_part_left(out)
    # the progress counts episodes, whatever their ids after a cut
    assert f"episode   {n}/{n}" in err and f"episode   {n + 1}/{n}" not in err


def test_a_part_that_keeps_dying_stops_the_lab_after_3_restarts(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    p = subprocess.Popen(
        [*LAB, "--speed", "20", "--episodes", "50", "--no-evaluate", "--out", str(out),
         "--http-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
    )  # fmt: skip

    def part(name: str) -> dict[str, int]:
        parts = out / "parts.json"
        return json.loads(parts.read_text())[name] if parts.exists() else {"restarts": -1}

    try:
        for k in range(4):
            _wait(f"agent start {k}", lambda k=k: part("agent")["restarts"] == k, p, 60)
            os.kill(part("agent")["pid"], signal.SIGKILL)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=30)
    assert p.returncode == 1, err
    assert "restarting it (3 of 3)" in err
    assert "tanklab: agent was killed by SIGKILL after 3 restarts; stopping the others." in err
    assert_no_part_left(out)


PROC_INTERRUPTS = """\
           CPU0       CPU1       CPU2
 26:          0          1          0  IO-APIC   4-edge      ttyS0
 36:          0    3660553          7  PCI-MSIX-0000:00:02.0   1-edge      virtio1-req.0
 39:     120155          0          0  PCI-MSIX-0000:00:03.0   2-edge      virtio2-output.0
 44:          0          0  PCI-MSIX-0000:00:04.0   3-edge      short line
NMI:          0          0          0   Non-maskable interrupts
LOC:   19556085   21233308   19000000   Local timer interrupts
ERR:          0
"""


def test_the_plc_gets_the_cpu_device_interrupts_disturb_least() -> None:
    from tanklab.parts import device_interrupts, quietest

    counts = device_interrupts(PROC_INTERRUPTS)
    assert counts == {0: 120155, 1: 3660554, 2: 7}  # devices only: not the timer, not NMIs
    assert quietest([0, 1, 2], counts) == 2
    assert quietest([0, 1], counts) == 0  # the disk's interrupts all land on CPU 1
    assert quietest([0, 1], {}) == 1  # nothing known: the last CPU, as before
    assert quietest([3, 5], {3: 10, 5: 10}) == 5
    assert device_interrupts("") == {}


def test_a_part_runs_on_the_cpus_it_is_given(tmp_path: Path) -> None:
    from tanklab.parts import Part, plc_core

    mine = sorted(os.sched_getaffinity(0))
    core = plc_core()
    if len(mine) < 2:
        assert core is None
    else:
        assert core is not None and len(core[0]) == 1
        assert core[0] | core[1] == set(mine) and not core[0] & core[1]
    sleep = ["timeit", "-n", "1", "-r", "1", "import time; time.sleep(30)"]
    pinned = Part("pinned", sleep, tmp_path / "pinned.log", cpus=frozenset(mine[:1]))
    free = Part("free", sleep, tmp_path / "free.log")
    try:
        pinned.start()
        free.start()
        assert pinned.pid is not None and free.pid is not None
        assert os.sched_getaffinity(pinned.pid) == set(mine[:1])
        assert os.sched_getaffinity(free.pid) == set(mine)
    finally:
        pinned.stop()
        free.stop()


def test_the_lab_with_the_pretrained_agent_moves_far_in_three_episodes(tmp_path: Path) -> None:
    """``--pretrained``: the shipped tuner proposes the gains (a factor 4 a step), the Ms check
    passes them, and the evaluated tuning beats the start and SIMC Tc = 20."""
    out = tmp_path / "lab"
    r = run_lab("--speed", "max", "--episodes", "3", "--eval-hold-s", "240", "--out", str(out),
                "--http-port", "0", "--pretrained", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["episodes"] == 3
    assert s["tuned"]["kd"] > 10 * s["initial"]["kd"] + 5.0  # past what a 0.25 trust region allows
    m = s["metrics"]
    assert m["tuned"]["iae"] < m["initial"]["iae"]
    assert m["tuned"]["iae"] < m["simc_tc20"]["iae"]


def test_the_lab_refuses_a_bad_pretrained_file_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    r = run_lab("--speed", "max", "--episodes", "2", "--out", str(tmp_path / "lab"),
                "--http-port", "0", "--pretrained", str(bad), timeout=120)  # fmt: skip
    assert r.returncode == 1
    assert "agent" in r.stderr and "bad.pt: not a readable model file" in r.stderr
