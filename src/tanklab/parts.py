"""Child processes of the lab: started with their logs in files, watched, restarted when they
die (at most ``MAX_RESTARTS`` times each, as compose's ``restart: on-failure:3``), stopped in
order."""

from __future__ import annotations

import os
import resource
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Part:
    name: str
    args: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    expected_exit: bool = False  # a part that finishes its job (the agent) may exit 0
    env: dict[str, str] = field(default_factory=dict)  # added to the lab's environment
    restart_args: list[str] = field(default_factory=list)  # added on a restart (--resume)
    restarts: int = 0
    cpus: frozenset[int] | None = None  # the CPUs it may run on (Linux); None: any
    _log: object = field(default=None, repr=False)

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self._log = log
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1"}
        args = [*self.args, *(self.restart_args if self.restarts else [])]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", *args],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        if self.cpus and hasattr(os, "sched_setaffinity"):  # before it has started a thread
            os.sched_setaffinity(self.proc.pid, self.cpus)

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def why(self) -> str:
        """How it ended: 'killed by SIGKILL', 'exited with code 1'."""
        rc = self.returncode
        if rc is None:
            return "is running"
        if rc < 0:
            try:
                return f"was killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f"was killed by signal {-rc}"
        return f"exited with code {rc}"

    def restart(self) -> None:
        """Start it again (its log goes on), with ``restart_args``."""
        self.stop()
        self.restarts += 1
        self.start()

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout)
        if self._log is not None:
            self._log.close()  # type: ignore[attr-defined]
            self._log = None
        return self.returncode


MAX_RESTARTS = 3


def held_plc(
    port: int,
    log_path: Path,
    *,
    speed: str,
    seed: int,
    noise_cm: float | None = None,
    extra: Sequence[str] = (),
) -> Part:
    """A soft-PLC on 127.0.0.1:``port``, held from its first scan (so a seeded run repeats), for
    a study, a sweep's run or an environment (``noise_cm`` None: the emulator's default)."""
    noise = [] if noise_cm is None else ["--noise-cm", f"{noise_cm:g}"]
    return Part(
        "plc",
        [
            "plc_emulator.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
            "--speed", speed, "--start-held", "--seed", str(seed), *noise,
            "--log-json", "--log-level", "warning", *extra,
        ],
        log_path,
    )  # fmt: skip


def device_interrupts(text: str) -> dict[int, int]:
    """Per CPU, the device interrupts in ``/proc/interrupts``' text: the numbered lines (the
    named ones, the timer and the IPIs, land on every CPU alike)."""
    lines = text.splitlines()
    if not lines:
        return {}
    cpus = [int(c[3:]) for c in lines[0].split() if c.startswith("CPU") and c[3:].isdigit()]
    out = dict.fromkeys(cpus, 0)
    for line in lines[1:]:
        label, _, rest = line.partition(":")
        if not label.strip().isdigit():
            continue
        for cpu, field_ in zip(cpus, rest.split(), strict=False):
            if field_.isdigit():
                out[cpu] += int(field_)
    return out


def quietest(cpus: Sequence[int], interrupts: dict[int, int]) -> int:
    """The CPU of ``cpus`` that device interrupts disturb least (the last of them on a tie)."""
    return min(sorted(cpus), key=lambda c: (interrupts.get(c, 0), -c))


def plc_core() -> tuple[frozenset[int], frozenset[int]] | None:
    """(the PLC's CPU, the others') for a lab whose soft-PLC gets a core of its own: of the
    CPUs this process may use, the one with the fewest device interrupts so far (an interrupt
    preempts even a SCHED_FIFO scan; on this VM the disk's all land on CPU 1), and the rest;
    None with fewer than two (or off Linux)."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    try:
        counts = device_interrupts(Path("/proc/interrupts").read_text(encoding="utf-8"))
    except OSError:
        counts = {}
    pick = quietest(cpus, counts)
    return frozenset({pick}), frozenset(c for c in cpus if c != pick)


def realtime_allowed(priority: int) -> bool:
    """Whether a process started from this one may run under SCHED_FIFO at ``priority``: as
    root (CAP_SYS_NICE) or within its RLIMIT_RTPRIO (Linux)."""
    if priority < 1 or not hasattr(os, "sched_setscheduler"):
        return False
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or priority <= soft


def died(parts: Sequence[Part]) -> Part | None:
    """The first part that has exited when it should not have (non-zero, or any exit of a server)."""
    for p in parts:
        rc = p.returncode
        if rc is not None and (rc != 0 or not p.expected_exit):
            return p
    return None


def stop_all(parts: Sequence[Part]) -> None:
    for p in reversed(parts):
        p.stop()


def free_port() -> int:
    """A loopback TCP port nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, part: Part, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if part.returncode is not None:
            raise RuntimeError(
                f"{part.name} exited with {part.returncode} while starting:\n{part.tail()}"
            )
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(
        f"{part.name} did not listen on port {port} within {timeout:g} s:\n{part.tail()}"
    )
