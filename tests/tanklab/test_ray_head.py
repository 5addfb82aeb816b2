"""A real Ray head (``ray start --head``, as Ray 2.61 wants it: with a token) on 127.0.0.1, and a
tiny sweep and a tiny pretraining sent to it with ``--address``, as the Ray tutorial says."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port, ray_lock
from tests.rl_agent.test_pretrain import TINY as PRETRAIN_TINY
from tests.tanklab.test_sweep import TINY as SWEEP_TINY
from tests.tanklab.test_sweep import ray_processes_gone

pytestmark = pytest.mark.timeout(900)
RAY = str(Path(sys.executable).parent / "ray")


def _env(token: str | None, tmp: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env |= {"RAY_USAGE_STATS_ENABLED": "0", "HOME": str(tmp)}  # no ~/.ray/auth_token of ours
    return env | ({"RAY_AUTH_TOKEN": token} if token else {})


@pytest.fixture(scope="module")
def head(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str, Path]]:
    """(address, token, a HOME) of a head started with a token of its own, stopped after; no
    other Ray runs meanwhile (``ray stop`` stops every one)."""
    with ray_lock(tmp_path_factory):
        yield from _head()


def _head() -> Iterator[tuple[str, str, Path]]:
    # Ray's sockets live under its temp dir, and an AF_UNIX path has at most 107 bytes: a short
    # one, not pytest's (deeper still under xdist)
    tmp = Path(tempfile.mkdtemp(prefix="tanklab-ray-", dir="/tmp"))
    token, port = secrets.token_hex(32), free_port()
    env = _env(token, tmp)
    r = subprocess.run(
        [RAY, "start", "--head", "--port", str(port), "--node-ip-address", "127.0.0.1",
         "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats",
         "--temp-dir", str(tmp / "session")],
        env=env, capture_output=True, text=True, timeout=180, check=False, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}", token, tmp
    finally:
        subprocess.run([RAY, "stop", "--force"], env=env, capture_output=True, timeout=180,
                       check=False)  # fmt: skip
        # `ray stop` leaves the head's agents (ray::DashboardAgent, ray::RuntimeEnvAgent) to
        # notice on their own; no other Ray runs now (the Ray tests share one worker)
        subprocess.run(["pkill", "-KILL", "-f", "ray::"], check=False, timeout=30)
        assert ray_processes_gone(timeout_s=60), "the Ray head's processes outlived ray stop"
        shutil.rmtree(tmp, ignore_errors=True)


def _run(args: list[str], env: dict[str, str], timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], env=env, capture_output=True, text=True,
                          timeout=timeout, check=False, stdin=subprocess.DEVNULL)  # fmt: skip


def test_a_client_without_the_token_is_told_in_one_line(
    head: tuple[str, str, Path], tmp_path: Path
) -> None:
    address, _, home = head
    r = _run(["tanklab.cli", "sweep", "--init-kp", "4", *SWEEP_TINY, "--address", address,
              "--out", str(tmp_path / "refused")], _env(None, home), timeout=180)  # fmt: skip
    assert r.returncode == 2, r.stderr[-3000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"tanklab sweep: error: the Ray cluster at {address} refused this "
                           "client: it wants the cluster's token")  # fmt: skip
    assert "RAY_AUTH_TOKEN" in last and "Traceback" not in r.stderr


def test_a_sweep_and_a_pretraining_on_the_head(head: tuple[str, str, Path], tmp_path: Path) -> None:
    address, token, home = head
    env = _env(token, home)
    out = tmp_path / "sweep"
    r = _run(["tanklab.cli", "sweep", "--init-kp", "2", "--init-kp", "4", *SWEEP_TINY,
              "--address", address, "--out", str(out)], env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"2 runs on the Ray cluster at {address}" in r.stderr
    runs = json.loads((out / "sweep.json").read_text(encoding="utf-8"))["runs"]
    assert [e["key"] for e in runs] == ["kp2_abs_du2_s0", "kp4_abs_du2_s0"]
    assert all(e["metrics"]["nominal"]["iae"] > 0 for e in runs)
    tuner = tmp_path / "tuner.pt"
    r = _run(["rl_agent.cli", "pretrain", "--out", str(tuner), "--address", address,
              *PRETRAIN_TINY], env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert tuner.stat().st_size > 1000 and tuner.with_suffix(".md").exists()
