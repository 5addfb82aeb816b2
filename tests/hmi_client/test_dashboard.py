"""The live web HMI end to end: a real soft-PLC, the dashboard server, headless Chromium."""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest

from hmi_client.config import PlcConnection
from hmi_client.dashboard.server import Dashboard
from hmi_client.tags import TagClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
OUTPUT = Path(__file__).resolve().parents[2] / "test-output"


class DashboardThread:
    def __init__(self, plc_port: int) -> None:
        self._loop = asyncio.new_event_loop()
        ready: Future[Dashboard] = Future()
        self._stop = asyncio.Event()

        async def main() -> None:
            d = Dashboard(
                TagClient(PlcConnection(port=plc_port, backoff_max_s=0.5)), port=0, poll_hz=10
            )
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
        self.url = self.dashboard.url

    def stop(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)
        self._loop.close()


@pytest.fixture
def dashboard(start_plc: Any) -> Iterator[tuple[Any, DashboardThread]]:
    plc = start_plc(speed=20.0)
    d = DashboardThread(plc.port)
    yield plc, d
    d.stop()


def post(url: str, body: Any) -> tuple[int, dict[str, Any]]:
    req = urllib.request.Request(
        url + "api/write",
        data=json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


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
            page.goto(d.url)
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
