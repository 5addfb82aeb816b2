"""The live web HMI end to end: a real soft-PLC, the dashboard server, headless Chromium."""

from __future__ import annotations

import asyncio
import functools
import json
import os
import re
import shutil
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest

from hmi_client.config import PlcConnection
from hmi_client.dashboard.audit import read_audit
from hmi_client.dashboard.server import Dashboard
from hmi_client.tags import TagClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
OUTPUT = Path(__file__).resolve().parents[2] / "test-output"


TOKEN = "test-token-0123456789abcdef"


class DashboardThread:
    def __init__(
        self, plc_port: int, audit: Path, *, read_only: bool = False, private_reads: bool = False
    ) -> None:
        self._loop = asyncio.new_event_loop()
        ready: Future[Dashboard] = Future()
        self._stop = asyncio.Event()
        self.audit = audit

        async def main() -> None:
            conn = PlcConnection(port=plc_port, backoff_max_s=0.5, read_only=read_only)
            d = Dashboard(
                TagClient(conn), port=0, poll_hz=10, token=TOKEN, audit_log=audit,
                private_reads=private_reads,
            )  # fmt: skip
            try:
                await d.start()
            except BaseException as exc:
                ready.set_exception(exc)
                return
            ready.set_result(d)
            await self._stop.wait()
            await d.close()

        self._thread = threading.Thread(
            target=lambda: self._loop.run_until_complete(main()), daemon=True
        )
        self._thread.start()
        self.dashboard = ready.result(timeout=15)
        self.url = self.dashboard.base_url  # the API's root; .dashboard.url has the token

    def stop(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)
        self._loop.close()


@pytest.fixture
def dashboard(start_plc: Any, tmp_path: Path) -> Iterator[tuple[Any, DashboardThread]]:
    plc = start_plc(speed=20.0)
    d = DashboardThread(plc.port, tmp_path / "audit.jsonl")
    yield plc, d
    d.stop()


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def post(
    url: str,
    body: Any,
    headers: dict[str, str] | None = None,
    *,
    raw: bytes | None = None,
) -> tuple[int, dict[str, Any]]:
    """POST /api/write as a script would: JSON with the token, unless ``headers`` say else."""
    req = urllib.request.Request(
        url + "api/write",
        data=raw if raw is not None else json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json", **AUTH} if headers is None else headers,
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def get(url: str, headers: dict[str, str] | None = None) -> int:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return int(r.status)
    except urllib.error.HTTPError as e:
        return int(e.code)


def test_api_writes_are_checked(dashboard: Any) -> None:
    plc, d = dashboard
    assert post(d.url, {"values": {"loop1.wsp": 61.5}})[0] == 200
    assert plc.value("loop1.wsp") == 61.5
    code, body = post(d.url, {"values": {"loop1.wsp": 500}})
    assert code == 400 and "outside" in body["error"] and "nothing was sent" in body["error"]
    code, body = post(d.url, {"values": {"loop1.out": 40}})  # in range, but the loop is in auto
    assert code == 409 and body["code"] == 3
    code, body = post(d.url, {"gains": {"kp": 3.0, "ki": 0.05, "kd": 0.0}})
    assert code == 200
    assert plc.value("loop1.gain") == pytest.approx(3.0)
    assert plc.value("loop1.reset") == pytest.approx(60 * 0.05 / 3.0, rel=1e-6)
    assert post(d.url, {"gains": {"kp": -1, "ki": 0, "kd": 0}})[0] == 400
    assert post(d.url, ["not", "an", "object"])[0] == 400
    with urllib.request.urlopen(d.url + "api/state", timeout=10) as r:
        state = json.loads(r.read())
    assert state["connected"] and "loop1.pv" in state["values"]
    entries = read_audit(d.audit)  # every request above, in order
    assert [(e["outcome"], e["status"]) for e in entries] == [
        ("written", 200), ("refused", 400), ("refused", 409), ("written", 200),
        ("refused", 400), ("refused", 400),
    ]  # fmt: skip
    first = entries[0]
    assert first["tags"] == ["loop1.wsp"] and first["new"] == {"loop1.wsp": 61.5}
    assert first["old"]["loop1.wsp"] == pytest.approx(60.0, abs=5) and first["client"].startswith(
        "127.0.0.1:"
    )
    assert entries[3]["tags"] == ["loop1.gain", "loop1.rate", "loop1.reset"]


def test_writes_need_the_token_their_own_origin_and_json(dashboard: Any) -> None:
    plc, d = dashboard
    before = {t: plc.value(t) for t in ("loop1.wsp", "loop1.gain", "plant.outflow_valve_pct")}
    attack = {"values": {"loop1.wsp": 90, "loop1.gain": 50, "plant.outflow_valve_pct": 0}}
    json_ct = {"Content-Type": "application/json"}
    cases = [
        (401, json_ct),  # no token
        (401, {**json_ct, "Authorization": "Bearer " + "x" * len(TOKEN)}),  # a wrong one
        (401, {**json_ct, "Authorization": TOKEN}),  # not as a Bearer
        (403, {**json_ct, **AUTH, "Origin": "http://evil.example"}),  # another site's page
        (403, {**json_ct, **AUTH, "Origin": "null"}),  # a sandboxed frame
        (415, {"Content-Type": "text/plain", **AUTH}),  # what a cross-site form may send
        (415, {"Content-Type": "application/x-www-form-urlencoded", **AUTH}),
    ]
    for status, headers in cases:
        code, body = post(d.url, attack, headers)
        assert (code, body["ok"]) == (status, False), headers
    time.sleep(0.3)  # a write would have reached the PLC by now
    assert {t: plc.value(t) for t in before} == before  # nothing was written
    entries = read_audit(d.audit)
    assert [e["status"] for e in entries] == [c[0] for c in cases]
    assert all(e["outcome"] == "refused" and e["tags"] == sorted(attack["values"]) for e in entries)
    assert entries[0]["new"] == {k: float(v) for k, v in attack["values"].items()}
    # the dashboard's own origin (as the page sends it) and a body with a charset are fine
    own = {"Content-Type": "application/json; charset=utf-8", **AUTH, "Origin": d.url.rstrip("/")}
    assert post(d.url, {"values": {"loop1.wsp": 61.0}}, own)[0] == 200
    assert plc.value("loop1.wsp") == 61.0
    # reads stay open on loopback, with or without the token
    assert get(d.url + "api/state") == 200 and get(d.url + "api/tags", AUTH) == 200
    assert post(d.url, None, raw=b"{" * (70 * 1024))[0] == 413


def test_a_read_only_dashboard_refuses_every_write(start_plc: Any, tmp_path: Path) -> None:
    plc = start_plc(speed=20.0)
    d = DashboardThread(plc.port, tmp_path / "audit.jsonl", read_only=True)
    try:
        sp = plc.value("loop1.wsp")
        code, body = post(d.url, {"values": {"loop1.wsp": sp + 1}})
        assert code == 403 and "read-only" in body["error"]
        assert post(d.url, {"gains": {"kp": 3.0, "ki": 0.05, "kd": 0.0}})[0] == 403
        assert plc.value("loop1.wsp") == sp
        assert [e["status"] for e in read_audit(d.audit)] == [403, 403]
        with urllib.request.urlopen(d.url + "api/state", timeout=10) as r:
            assert json.loads(r.read())["read_only"] is True  # the page greys its controls
    finally:
        d.stop()


def test_private_reads_need_the_token(start_plc: Any, tmp_path: Path) -> None:
    """What a dashboard bound off loopback does (Access.for_bind), here on 127.0.0.1."""
    plc = start_plc(speed=20.0)
    d = DashboardThread(plc.port, tmp_path / "audit.jsonl", private_reads=True)
    try:
        for path in ("api/state", "api/tags", "api/stream"):
            assert get(d.url + path) == 401
            assert get(d.url + path, {"Authorization": "Bearer wrong-token-0123456789"}) == 401
        assert get(d.url + "api/state", AUTH) == 200
        assert get(d.url + "api/tags?token=" + TOKEN) == 200
        with urllib.request.urlopen(d.url + "api/stream?token=" + TOKEN, timeout=10) as r:
            assert r.readline().startswith(b"data: ")  # an EventSource passes it this way
        assert get(d.url) == 200  # the page itself: it must load to pick up its token
    finally:
        d.stop()


def test_stream_sends_snapshots(dashboard: Any) -> None:
    _, d = dashboard
    with urllib.request.urlopen(d.url + "api/stream", timeout=10) as r:
        assert r.headers["Content-Type"].startswith("text/event-stream")
        snaps = []
        while len(snaps) < 3:
            line = r.readline().decode()
            if line.startswith("data: "):
                snaps.append(json.loads(line[6:]))
    times = [s["values"]["plant.time_s"] for s in snaps]
    assert times == sorted(times) and times[-1] > times[0]


@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="chromium not installed (make system-deps)",
)
def test_page_in_headless_chromium(dashboard: Any, tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    assert CHROMIUM is not None, "chromium is missing: `make test` installs it"
    plc, d = dashboard
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 950})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(d.dashboard.url)  # the URL the dashboard prints, with its token
            assert "token" not in page.url  # taken out of the address bar once the page has it
            expect(page.get_by_test_id("conn")).to_have_text("PLC online", timeout=10_000)
            expect(page.get_by_test_id("loop1-pv")).to_have_text(
                re.compile(r"^6\d\.\d{3}$"), timeout=10_000
            )
            t0 = float(page.get_by_test_id("plant-time").inner_text())
            page.wait_for_function(
                f"parseFloat(document.getElementById('plant-time').textContent) > {t0 + 5}",
                timeout=10_000,
            )  # values move as the plant runs
            page.on("dialog", lambda dialog: dialog.accept())  # the confirmation before a write
            page.get_by_test_id("in-sp").fill("62.5")
            page.get_by_test_id("write-sp").click()
            expect(page.get_by_test_id("msg")).to_contain_text(
                "written: loop1.wsp = 62.5", timeout=10_000
            )
            assert plc.value("loop1.wsp") == 62.5  # it reached the PLC's register
            expect(page.get_by_test_id("loop1-wsp")).to_have_text("62.50", timeout=10_000)
            page.get_by_test_id("in-sp").fill("250")
            page.get_by_test_id("write-sp").click()
            expect(page.get_by_test_id("msg")).to_contain_text("refused", timeout=10_000)
            expect(page.get_by_test_id("msg")).to_contain_text("outside 0..100")
            assert plc.value("loop1.wsp") == 62.5
            page.wait_for_timeout(3000)  # let the trend show the response to the step
            OUTPUT.mkdir(exist_ok=True)
            for target in (tmp_path / "dashboard.png", OUTPUT / "dashboard.png"):
                page.screenshot(path=str(target), full_page=True)
            assert (OUTPUT / "dashboard.png").stat().st_size > 20_000
            plc.stop()  # the PLC goes away: the page says so
            expect(page.get_by_test_id("conn")).to_contain_text("offline", timeout=15_000)
            assert errors == []
        finally:
            browser.close()


ATTACK = """<!doctype html><title>cat pictures</title><script>
const body = JSON.stringify({values: {"loop1.wsp": 90, "loop1.gain": 50, "plant.outflow_valve_pct": 0}});
Promise.allSettled([
  fetch("DASH/api/write", {method: "POST", mode: "no-cors", headers: {"Content-Type": "text/plain"}, body}),
  fetch("DASH/api/write", {method: "POST", headers: {"Content-Type": "application/json"}, body}),
]).then(() => { document.title = "done"; });
</script>"""


@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="chromium not installed (make system-deps)",
)
def test_another_sites_page_cannot_write_through_the_browser(
    dashboard: Any, tmp_path: Path
) -> None:
    """The issue's attack: a page the operator opens posts to the dashboard from its origin."""
    import http.server

    from playwright.sync_api import sync_playwright

    assert CHROMIUM is not None
    plc, d = dashboard
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text(ATTACK.replace("DASH/", d.url), encoding="utf-8")
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    before = {t: plc.value(t) for t in ("loop1.wsp", "loop1.gain", "plant.outflow_valve_pct")}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM,
                args=["--headless", "--no-sandbox", "--disable-gpu",
                      "--disable-background-networking"],
            )  # fmt: skip
            try:
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{evil.server_address[1]}/index.html")
                page.wait_for_function("document.title === 'done'", timeout=10_000)
            finally:
                browser.close()
    finally:
        evil.shutdown()
        evil.server_close()
    time.sleep(0.3)
    assert {t: plc.value(t) for t in before} == before
    entries = read_audit(d.audit)
    # the no-cors text/plain POST arrives and is refused; the JSON one is stopped by the
    # browser's CORS preflight (the dashboard allows no other origin), so never arrives
    assert [(e["status"], e["outcome"]) for e in entries] == [(401, "refused")]
    assert entries[0]["origin"] == f"http://127.0.0.1:{evil.server_address[1]}"
