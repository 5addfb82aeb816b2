"""The dashboard's access rules as pure functions, and their configuration."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hmi_client.config import DashboardConfig
from hmi_client.dashboard.access import Access, is_loopback, new_token
from labcore import config as labconfig

TOKEN = new_token()
JSON = {"content-type": "application/json", "authorization": f"Bearer {TOKEN}", "host": "h:1"}


@pytest.mark.parametrize(
    ("host", "loopback"),
    [("127.0.0.1", True), ("127.3.4.5", True), ("::1", True), ("[::1]", True),
     ("localhost", True), ("0.0.0.0", False), ("::", False), ("192.168.1.20", False),
     ("plc-hmi.plant", False)],
)  # fmt: skip
def test_reads_are_open_only_on_loopback(host: str, loopback: bool) -> None:
    a = Access.for_bind(TOKEN, host)
    assert (a.check_read({}, {}) is None) is loopback
    assert a.check_read({"authorization": f"Bearer {TOKEN}"}, {}) is None
    assert a.check_read({}, {"token": TOKEN}) is None
    assert is_loopback(host) is loopback
    assert Access.for_bind(TOKEN, host, private_reads=True).check_read({}, {}) is not None


def test_write_rules_in_order() -> None:
    a = Access.for_bind(TOKEN, "127.0.0.1", origins=["https://hmi.plant/"])
    assert a.check_write(JSON, "http") is None
    assert a.check_write({**JSON, "origin": "http://h:1"}, "http") is None
    assert a.check_write({**JSON, "origin": "https://hmi.plant"}, "http") is None  # allowed
    refusal = a.check_write({**JSON, "origin": "https://h:1"}, "http")  # another scheme
    assert refusal is not None and refusal.status == 403
    no_token = {k: v for k, v in JSON.items() if k != "authorization"}
    assert [
        r.status if (r := a.check_write(h, "http")) else 200
        for h in (no_token, {**JSON, "authorization": f"bearer {TOKEN}"},
                  {**JSON, "authorization": f"Basic {TOKEN}"},
                  {**JSON, "authorization": "Bearer " + TOKEN[:-1]},
                  {**JSON, "content-type": "text/plain;charset=UTF-8"},
                  {**no_token, "origin": "http://evil", "content-type": "text/plain"})
    ] == [401, 200, 401, 401, 415, 401]  # fmt: skip
    ro = Access.for_bind(TOKEN, "127.0.0.1", read_only=True).check_write(JSON, "http")
    assert ro is not None and ro.status == 403


def test_a_short_token_is_refused() -> None:
    with pytest.raises(ValueError, match="16"):
        Access(token="short")
    with pytest.raises(labconfig.ConfigInvalid, match=r"dashboard\.token"):
        labconfig.load(DashboardConfig, section="dashboard", overrides={"token": "short"})
    assert (
        labconfig.load(DashboardConfig, section="dashboard", overrides={"token": ""}).token is None
    )


def test_the_cli_names_a_bad_token_and_exits_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hmi_client.cli", "dashboard", "--port", "1"],
        env={**os.environ, "TANKLAB_DASHBOARD_TOKEN": "too-short"},
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert r.returncode == 2 and "dashboard.token" in r.stderr, r.stderr
