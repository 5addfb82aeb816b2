"""docker-compose.yml: valid offline, and its services' commands work as local processes.

Docker cannot run here, so each service's command (interpolated by docker-compose itself) is run
as a process on loopback, host names mapped to 127.0.0.1, the named volume to a directory.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from hmi_client.config import PlcConnection
from hmi_client.data import read_events, read_rows
from hmi_client.tags import TagClient
from rl_agent.history import read_history
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = shutil.which("docker-compose")
needs_compose = pytest.mark.skipif(
    COMPOSE is None and not os.environ.get("CI"), reason="docker-compose not installed"
)


def compose_config(env: dict[str, str]) -> dict[str, Any]:
    assert COMPOSE is not None, "docker-compose is missing: `make test` installs it"
    out = subprocess.run(
        [COMPOSE, "-f", str(ROOT / "docker-compose.yml"), "config"],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **env},
        timeout=60,
        cwd=ROOT,
    )
    return yaml.safe_load(out.stdout)  # type: ignore[no-any-return]


def port(p: Any) -> tuple[str, int, int]:
    """(host address, published, target) of a port as ``config`` prints it: the long form
    (compose v2) or ``HOST:PUBLISHED:TARGET/tcp`` (the Debian docker-compose)."""
    if isinstance(p, dict):
        return p.get("host_ip", "0.0.0.0"), int(p["published"]), int(p["target"])
    host, published, target = str(p).split("/")[0].rsplit(":", 2)
    return host, int(published), int(target)


@needs_compose
def test_compose_file_is_valid() -> None:
    assert COMPOSE is not None
    r = subprocess.run(
        [COMPOSE, "-f", "docker-compose.yml", "config", "-q"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    cfg = compose_config({})
    assert set(cfg["services"]) == {"plc", "hmi", "dashboard", "agent"}
    plc = cfg["services"]["plc"]
    assert "healthcheck" in plc and port(plc["ports"][0]) == ("127.0.0.1", 5020, 502)
    for name in ("hmi", "agent", "dashboard"):
        assert cfg["services"][name]["depends_on"]["plc"]["condition"] == "service_healthy"
    volumes = [
        v if isinstance(v, str) else f"{v['source']}:{v['target']}"
        for n in ("hmi", "agent")
        for v in cfg["services"][n]["volumes"]
    ]
    assert {v.split(":")[0] for v in volumes} == {"data"}
    assert "data" in cfg["volumes"]
    assert all("restart" in s for s in cfg["services"].values())
    # published ports listen on loopback only, unless TANKLAB_PUBLISH_HOST widens them
    published = [port(p) for s in cfg["services"].values() for p in s.get("ports", [])]
    assert sorted(published) == [("127.0.0.1", 5020, 502), ("127.0.0.1", 8080, 8080)]
    wide = compose_config({"TANKLAB_PUBLISH_HOST": "0.0.0.0"})
    assert {port(p)[0] for s in wide["services"].values() for p in s.get("ports", [])} == {
        "0.0.0.0"
    }


def localise(words: list[str], mapping: dict[str, str]) -> list[str]:
    """The container's names as this machine's: a word, or a path under a mapped volume."""
    out = []
    for w in words:
        head, sep, rest = w.partition("/data/")
        out.append(mapping["/data"] + "/" + rest if not head and sep else mapping.get(w, w))
    return out


class ComposeAsProcesses:
    """The services of ``cfg`` as local processes: their commands, environments and restart
    policies as docker compose applies them (``on-failure[:N]``: again after a non-zero exit,
    at most N times; ``unless-stopped``/``always``: again after any exit)."""

    def __init__(self, cfg: dict[str, Any], tmp_path: Path) -> None:
        self.cfg, self.dir = cfg, tmp_path
        self.modbus, self.http = free_port(), free_port()
        self.mapping = {
            "502": str(self.modbus), "8080": str(self.http), "0.0.0.0": "127.0.0.1",
            "plc": "127.0.0.1", "/data": str(tmp_path / "data"),
        }  # fmt: skip
        self.bindir = Path(sys.executable).parent
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.restarts: dict[str, int] = {}

    def start(self, name: str) -> None:
        svc = self.cfg["services"][name]
        cmd = localise(svc["command"], self.mapping)
        cmd[0] = str(self.bindir / cmd[0])  # the console script installed with the package
        env = {
            **os.environ,
            **{k: self.mapping.get(str(v), str(v)) for k, v in svc.get("environment", {}).items()},
        }
        log = open(self.dir / f"{name}.log", "ab")  # noqa: SIM115 - the process owns it
        self.procs[name] = subprocess.Popen(
            cmd, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )

    def healthy(self, name: str) -> bool:
        test = localise(self.cfg["services"][name]["healthcheck"]["test"][1:], self.mapping)
        test[0] = str(self.bindir / test[0])
        return subprocess.run(test, capture_output=True, timeout=30, check=False).returncode == 0

    def wait_healthy(self, name: str, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while not self.healthy(name):
            assert time.monotonic() < deadline, self.log(name)
            time.sleep(0.3)

    def log(self, name: str) -> str:
        return (self.dir / f"{name}.log").read_text(errors="replace")

    def supervise(self) -> None:
        """Restart what died, as the service's restart policy says."""
        for name, p in list(self.procs.items()):
            rc = p.poll()
            if rc is None:
                continue
            policy, _, most = str(self.cfg["services"][name].get("restart", "no")).partition(":")
            again = policy in ("always", "unless-stopped") or (policy == "on-failure" and rc != 0)
            if again and (not most or self.restarts.get(name, 0) < int(most)):
                self.restarts[name] = self.restarts.get(name, 0) + 1
                if name != "plc":
                    self.wait_healthy("plc")  # depends_on: plc healthy
                self.start(name)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)


@needs_compose
def test_the_compose_lab_survives_kill_9_of_each_part(tmp_path: Path) -> None:
    """As `tanklab lab`'s test: the agent, the HMI (mid-episode) and the PLC (mid-episode)
    killed in turn, each brought back by its compose restart policy."""
    n = 5
    lab = ComposeAsProcesses(
        compose_config(
            {"TANKLAB_SPEED": "50", "TANKLAB_EPISODES": str(n), "TANKLAB_HOLD_S": "100"}
        ),
        tmp_path,
    )
    data_dir = tmp_path / "data"
    history = data_dir / "agent" / "gains.csv"

    def learned() -> int:
        return len(read_history(history)) if history.exists() else 0

    def mid_episode() -> bool:
        if not (data_dir / "events.jsonl").exists():
            return False
        kinds = [e["event"] for e in read_events(data_dir)
                 if e["event"] in ("episode_start", "episode_end")]  # fmt: skip
        return bool(kinds) and kinds[-1] == "episode_start"

    def until(what: str, check: Callable[[], bool], timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while not check():
            lab.supervise()
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.05)

    try:
        lab.start("plc")
        lab.wait_healthy("plc")
        for name in ("agent", "dashboard", "hmi"):
            lab.start(name)
        until("episode 1 learned", lambda: learned() >= 1)
        lab.procs["agent"].kill()
        until("episode 2 learned, the next running", lambda: learned() >= 2 and mid_episode())
        lab.procs["hmi"].kill()
        until("episode 3 learned, the next running", lambda: learned() >= 3 and mid_episode())
        lab.procs["plc"].kill()
        until("the agent done", lambda: lab.procs["agent"].poll() == 0, timeout=240)
        until("the HMI done", lambda: lab.procs["hmi"].poll() == 0, timeout=60)
    finally:
        lab.stop()
    assert lab.restarts["agent"] >= 1 and lab.restarts["hmi"] >= 1 and lab.restarts["plc"] == 1
    assert max(lab.restarts.values()) <= 3
    rows = read_history(history)
    assert len(rows) == n and len({r.episode for r in rows}) == n
    events = read_events(data_dir)
    ended = [e["episode"] for e in events if e["event"] == "episode_end" and e.get("training")]
    assert ended == [r.episode for r in rows]  # exactly n, each counted and learned once
    discarded = {e["episode"] for e in events if e["event"] == "episode_discarded"}
    assert len(discarded) >= 2 and not discarded & set(ended)
    assert max(r.plc_run for r in read_rows(data_dir)) == 1


@needs_compose
def test_services_run_as_local_processes(tmp_path: Path) -> None:
    cfg = compose_config(
        {
            "TANKLAB_SPEED": "max",
            "TANKLAB_EPISODES": "2",
            "TANKLAB_HOLD_S": "30",
        }
    )
    lab = ComposeAsProcesses(cfg, tmp_path)
    modbus, http, procs, start = lab.modbus, lab.http, lab.procs, lab.start

    try:
        start("plc")
        lab.wait_healthy("plc")
        start("agent")
        start("dashboard")
        time.sleep(1.0)
        start("hmi")
        # kill -9 the HMI once the agent has answered the first episode, and bring it back as
        # compose's `restart: on-failure` does: the same command (with --resume)
        history = tmp_path / "data" / "agent" / "gains.csv"
        deadline = time.monotonic() + 120
        while not (history.exists() and read_history(history)):
            assert time.monotonic() < deadline and procs["hmi"].poll() is None
            time.sleep(0.05)
        procs["hmi"].kill()
        procs["hmi"].wait(timeout=10)
        start("hmi")
        assert procs["agent"].wait(timeout=180) == 0, (tmp_path / "agent.log").read_text()
        assert procs["hmi"].wait(timeout=60) == 0, (tmp_path / "hmi.log").read_text()
        rows = read_history(history)
        assert len(rows) == 2 and len({r.episode for r in rows}) == 2
        ended = [e["episode"] for e in read_events(tmp_path / "data")
                 if e["event"] == "episode_end" and e.get("training")]  # fmt: skip
        assert ended == [r.episode for r in rows]  # each counted and learned from once

        async def read() -> dict[str, float]:
            async with TagClient(PlcConnection(port=modbus)) as c:
                return await c.read("lab.agent_ack", "loop1.gain")

        v = asyncio.run(read())
        assert v["lab.agent_ack"] == rows[-1].episode  # the agent answered the last episode
        # what it wrote is on the PLC. The two episodes are its critic's warm-up, and the last
        # runs the actor's own gains (on_policy_last): after episode 1 it wrote the start's,
        # projected onto the Ms wall (kp 3.91), not a draw
        assert not rows[0].explored and rows[0].refused and rows[0].written_kp != 4.0
        second = [r.kp for r in read_rows(tmp_path / "data") if r.episode == rows[1].episode]
        assert second and all(kp == pytest.approx(rows[0].written_kp, rel=1e-6) for kp in second)
        assert v["loop1.gain"] == pytest.approx(rows[-1].written_kp, rel=1e-6)
        import urllib.error
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{http}/api/state", timeout=10) as r:
            assert r.status == 200
        log = (tmp_path / "dashboard.log").read_text()
        assert re.search(rf"open http://127\.0\.0\.1:{http}/\?token=[\w-]{{16,}}", log), log
        req = urllib.request.Request(
            f"http://127.0.0.1:{http}/api/write", data=b'{"values": {"loop1.wsp": 70}}',
            headers={"Content-Type": "application/json"}, method="POST",
        )  # fmt: skip
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(req, timeout=10)
        assert refused.value.code == 401  # the compose dashboard writes only with its token
        audit = (tmp_path / "data" / "dashboard-audit.jsonl").read_text().splitlines()
        assert [json.loads(line)["status"] for line in audit] == [401]
    finally:
        lab.stop()
