"""Shared fixtures: a real soft-PLC on a free loopback port, stopped cleanly; a leak check."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import threading
from collections.abc import Iterator
from concurrent.futures import Future
from typing import Any

import pytest

from plc_emulator.config import EmulatorConfig
from plc_emulator.plc import SoftPlc

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A loopback TCP port nothing listens on right now."""
    import socket

    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


class RunningPlc:
    """A SoftPlc serving from its own thread and event loop, as a separate process would."""

    def __init__(self, cfg: EmulatorConfig) -> None:
        self.cfg = cfg
        self._loop = asyncio.new_event_loop()
        self._ready: Future[SoftPlc] = Future()
        self._thread = threading.Thread(target=self._main, name="soft-plc", daemon=True)
        self._thread.start()
        self.plc = self._ready.result(timeout=10)
        self.port = self.plc.port
        self.engine = self.plc.engine

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def serve() -> None:
            plc = SoftPlc(self.cfg)
            try:
                await plc.start()
            except BaseException as exc:
                self._ready.set_exception(exc)
                return
            self._ready.set_result(plc)
            try:
                await plc.wait()
            finally:
                await plc.close()

        self._loop.run_until_complete(serve())
        self._loop.close()

    def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` on the PLC's loop thread (engine state is not thread safe)."""
        fut: Future[Any] = Future()

        def run() -> None:
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:
                fut.set_exception(exc)

        self._loop.call_soon_threadsafe(run)
        return fut.result(timeout=10)

    def value(self, tag: str) -> float:
        return float(self.call(lambda: self.engine.image.values[tag]))

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.plc.stop)
            self._thread.join(timeout=10)
        assert not self._thread.is_alive(), "soft-PLC thread did not stop"


@pytest.fixture
def start_plc() -> Iterator[Any]:
    """Factory: ``start_plc(speed='max', float_format='FP_LB', ...)`` -> RunningPlc."""
    running: list[RunningPlc] = []

    def start(**overrides: Any) -> RunningPlc:
        cfg = EmulatorConfig(**{"host": LOOPBACK, "port": 0, "seed": 1, **overrides})
        plc = RunningPlc(cfg)
        running.append(plc)
        return plc

    yield start
    for plc in running:
        plc.stop()


@pytest.fixture(autouse=True)
def _no_leaked_threads() -> Iterator[None]:
    before = {t.ident for t in threading.enumerate()}
    yield
    leaked = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    for t in leaked:
        t.join(timeout=5)
    leaked = [t.name for t in leaked if t.is_alive()]
    assert not leaked, f"test leaked threads: {leaked}"


class PlcProcess:
    """`plc-emulator serve` as its own process (what users and the HMI talk to)."""

    def __init__(self, args: list[str], log_path: Any) -> None:
        import json
        import subprocess
        import sys
        import time

        self.log_path = log_path
        self._log = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "plc_emulator.cli",
                "serve",
                "--host",
                LOOPBACK,
                "--port",
                "0",
                "--log-json",
                *args,
                # Seeded unless the test seeds it: the level's measurement noise repeats from run
                # to run, so a fitted model or a metric is the same number every time.
                *([] if "--seed" in args else ["--seed", "0"]),
            ],
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            stdin=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 20
        self.port = 0
        while time.monotonic() < deadline and not self.port:
            if self.proc.poll() is not None:
                raise RuntimeError(f"plc-emulator exited {self.proc.returncode}: {self.log()}")
            for line in self.log().splitlines():
                if '"plc_started"' in line:
                    self.port = int(json.loads(line)["port"])
            time.sleep(0.05)
        if not self.port:
            self.stop()
            raise RuntimeError(f"plc-emulator did not start: {self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(encoding="utf-8")

    def stop(self, sig: int | None = None) -> int:
        import signal
        import subprocess

        if self.proc.poll() is None:
            self.proc.send_signal(sig or signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def plc_process(tmp_path: Any) -> Iterator[Any]:
    """Factory: ``plc_process('--speed', 'max')`` -> PlcProcess on a free loopback port."""
    started: list[PlcProcess] = []

    def start(*args: str) -> PlcProcess:
        p = PlcProcess(list(args), tmp_path / f"plc-{len(started)}.log")
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()


@pytest.fixture(autouse=True, scope="session")
def _quiet_logs() -> None:
    from labcore import logs

    logs.configure(level="warning", json=False)


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_the_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Stable-Baselines3 makes a log folder for every learn(), in the system's temp folder
    unless SB3_LOGDIR says where (the SB3 example's subprocess inherits it)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3-logs")))
        yield


@pytest.fixture(scope="session")
def operations_record(tmp_path_factory: Any) -> Any:
    """A day of operation in miniature, recorded once for the session through a real soft-PLC
    process: ``hmi-client run operations`` for 3 plant hours at SIMC Tc = 20 on the paper's
    rig, one valve disturbance and one retune by hand. The directory; tests copy what they
    change. Once per process (an xdist worker may set a session fixture up again)."""
    import subprocess
    import sys

    if _OPERATIONS:
        return _OPERATIONS[0]
    tmp = tmp_path_factory.mktemp("operations")
    plc = PlcProcess(["--speed", "max", "--seed", "3"], tmp / "plc.log")
    try:
        r = subprocess.run(
            [sys.executable, "-m", "hmi_client.cli", "--port", str(plc.port), "run", "operations",
             "--hours", "3", "--seed", "3", "--retunes", "1", "--disturbances", "1",
             "--gains", f"{OPS_GAINS[0]},{OPS_GAINS[1]},{OPS_GAINS[2]}", "--out", str(tmp / "ops"),
             "--json"],
            capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL, check=False,
        )  # fmt: skip
    finally:
        plc.stop()
    assert r.returncode == 0, r.stderr
    _OPERATIONS.append(tmp / "ops")
    return tmp / "ops"


_OPERATIONS: list[Any] = []


OPS_GAINS = (2.997, 0.02565, 0.0)  # SIMC Tc = 20 on the paper's FOPDT model


# ----- running in parallel (pytest-xdist, `make test`'s -n auto) ------------------------------
# Tests go to whichever worker is free. Those that start a Ray never run at the same time: a
# local Ray per test is two cores' worth, and the head's test ends with `ray stop`, which stops
# every Ray on the machine. They hold one lock file, shared by every worker of the run, while
# they run. (xdist's `--dist loadgroup` would do it, but with pytest 9.2 its group marks are
# lost: it renames `item._nodeid`, which pytest 9 no longer reads.) The fixtures built for a
# module or a session are memoised per process instead of rebuilt when a worker's queue runs
# short; a worker that runs one of their tests builds them once.
RAY_TESTS = (
    "tests/tanklab/test_ray_head.py::",
    "tests/tanklab/test_reproduce.py::test_the_appendix_grid_runs_on_ray_beside_the_papers_table",
    "tests/tanklab/test_sweep.py::test_a_tiny_sweep_on_a_local_ray",
    "tests/rl_agent/test_pretrain.py::test_tasks_run_on_a_local_ray_in_order",
    "tests/test_docs_commands.py::test_the_page_runs[docs/tutorials/ray-sweep.md]",
)


def _run_dir(factory: pytest.TempPathFactory) -> Any:
    """A directory every worker of this run shares (the workers' base temps' parent)."""
    base = factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def ray_lock(factory: pytest.TempPathFactory) -> Iterator[None]:
    """Held while a Ray runs: no other worker of this run starts one meanwhile."""
    with open(_run_dir(factory) / "ray.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        yield


@pytest.fixture(autouse=True)
def _one_ray_at_a_time(request: pytest.FixtureRequest, tmp_path_factory: Any) -> Iterator[None]:
    # the Ray head's module fixture holds the lock itself, from its start to its `ray stop`
    mine = any(request.node.nodeid.startswith(t) for t in RAY_TESTS)
    if not mine or request.node.nodeid.startswith("tests/tanklab/test_ray_head.py::"):
        yield
        return
    with ray_lock(tmp_path_factory):
        yield


# `make test-fast` runs the tests marked `fast`: those that start no server (no soft-PLC, no
# process, no browser, no Ray), by the fixtures they take and what their module uses.
SERVER_FIXTURES = {"plc_process", "start_plc", "study", "head", "operations_record"}
SERVER_WORDS = ("subprocess", "Popen", "run_tanklab", "SoftPlc", "plc_process", "start_plc",
                "chromium", "playwright", "cluster.session", "docblocks", "serve_plc")  # fmt: skip
_STARTS_SERVERS: dict[str, bool] = {}


def _starts_servers(item: pytest.Item) -> bool:
    if SERVER_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    path = str(item.path)
    if path not in _STARTS_SERVERS:
        text = item.path.read_text(encoding="utf-8")
        _STARTS_SERVERS[path] = any(w in text for w in SERVER_WORDS)
    return _STARTS_SERVERS[path]


def pytest_collection_modifyitems(config: Any, items: list[pytest.Item]) -> None:
    for item in items:
        if not _starts_servers(item):
            item.add_marker(pytest.mark.fast)
