"""The dashboard's server: polls the PLC through the tag client, streams it to the page.

    GET  /              the page (faceplates, trends, controls)
    GET  /api/tags      the tags the page shows, with units, ranges and access
    GET  /api/state     connection state, latest values and the trend history
    GET  /api/stream    server-sent events: one JSON snapshot each poll
    POST /api/write     {"values": {"loop1.wsp": 62}} or {"gains": {"kp": 3, "ki": 0.05, "kd": 0}}
                        -> 200 {"ok": true, "written": {...}}; 400 for a value the map refuses
                        (nothing sent), 409 when the PLC refuses (with its exception code),
                        503 when the PLC is unreachable

Everything goes through ``TagClient``: the same checks as the CLI, and no pymodbus here.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import deque
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import structlog
import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from hc900 import LEVEL, PidGains
from hmi_client.errors import PlcError, RequestRefused, TagError
from hmi_client.tags import TagClient

log = structlog.get_logger("hmi_client")
STATIC = Path(__file__).with_name("static")
WATCHED = (
    "plant.time_s", "loop1.pv", "loop1.wsp", "loop1.out", "loop1.gain", "loop1.reset", "loop1.rate",
    "loop1.auto", "loop1.out_lo", "loop1.out_hi", "loop2.pv", "loop2.wsp", "loop2.out", "loop2.gain",
    "loop2.reset", "loop2.rate", "loop2.auto", "plant.level_cm", "plant.inflow_lpm", "plant.outflow_lpm",
    "plant.pump_pct", "plant.outflow_valve_pct", "lab.episode", "lab.fallback_count", "lab.speed",
)  # fmt: skip
TREND = ("plant.time_s", "loop1.pv", "loop1.wsp", "loop1.out", "loop2.out", "loop1.gain", "loop1.reset",
         "loop1.rate", "lab.episode")  # fmt: skip


class LiveState:
    """The latest values and a bounded trend history, kept by one polling task."""

    def __init__(self, plc: TagClient, *, poll_hz: float = 5.0, history: int = 3000) -> None:
        self.plc = plc
        self.tags = tuple(t for t in WATCHED if t in plc.map)
        self.poll_s = 1.0 / poll_hz
        self.values: dict[str, float] = {}
        self.history: deque[list[float]] = deque(maxlen=history)
        self.connected = False
        self.last_ok = 0.0
        self.error = ""
        self.changed = asyncio.Condition()
        self.seq = 0

    def snapshot(self) -> dict[str, Any]:
        age = time.time() - self.last_ok if self.last_ok else None
        return {
            "seq": self.seq,
            "connected": self.connected,
            "age_s": age,
            "error": self.error,
            "values": self.values,
            "wall_time": time.time(),
        }

    async def run(self, stop: asyncio.Event) -> None:
        delay = self.plc.conn.backoff_s
        while not stop.is_set():
            try:
                if not self.connected:
                    await self.plc.connect()
                    self.connected, self.error, delay = True, "", self.plc.conn.backoff_s
                self.values = await self.plc.read(*self.tags)
                self.last_ok = time.time()
                t = self.values.get("plant.time_s", self.last_ok)
                if not self.history or t != self.history[-1][0]:
                    self.history.append([t, *(self.values.get(k, float("nan")) for k in TREND[1:])])
                wait = self.poll_s
            except PlcError as exc:
                self.connected, self.error = False, str(exc)
                await self.plc.close()
                wait, delay = delay, min(max(delay * 2, 0.1), self.plc.conn.backoff_max_s)
            self.seq += 1
            async with self.changed:
                self.changed.notify_all()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=wait)


def build_app(plc: TagClient, state: LiveState) -> Starlette:
    async def index(_: Request) -> Response:
        return FileResponse(STATIC / "index.html")

    async def tags(_: Request) -> Response:
        out = []
        for name in state.tags:
            t = plc.map[name]
            out.append(
                {
                    "name": name,
                    "unit": t.unit,
                    "access": t.access.value,
                    "description": t.description,
                    "range": [t.lo if t.lo > -1e300 else None, t.hi if t.hi < 1e300 else None],
                }
            )
        return JSONResponse({"tags": out, "trend": list(TREND)})

    async def api_state(_: Request) -> Response:
        return JSONResponse({**state.snapshot(), "history": list(state.history)})

    async def stream(request: Request) -> Response:
        async def events() -> AsyncIterator[str]:
            seen = -1
            while not await request.is_disconnected():
                async with state.changed:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(state.changed.wait(), timeout=2.0)
                if state.seq != seen:
                    seen = state.seq
                    yield f"data: {json.dumps(state.snapshot())}\n\n"
                else:
                    yield ": keep-alive\n\n"

        return StreamingResponse(
            events(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    async def write(request: Request) -> Response:
        try:
            body = await request.json()
        except json.JSONDecodeError:
            return JSONResponse({"ok": False, "error": "the body is not JSON"}, status_code=400)
        try:
            if not isinstance(body, dict):
                raise TagError("the body must be a JSON object")
            if "gains" in body:
                g = body["gains"]
                if not isinstance(g, dict):
                    raise TagError("gains must be an object with kp, ki, kd")
                try:
                    gains = PidGains(kp=float(g["kp"]), ki=float(g["ki"]), kd=float(g["kd"]))
                except (KeyError, TypeError, ValueError) as exc:
                    raise TagError(f"gains: {exc}") from None
                values = LEVEL.tuning_values(plc.tuning_for(gains))
            else:
                raw = body.get("values")
                if not isinstance(raw, dict) or not raw:
                    raise TagError("values must be an object of tag: number")
                values = {str(k): float(v) for k, v in raw.items()}
            plc.check_write(values)
            await plc.write(values)
        except TagError as exc:
            return JSONResponse(
                {"ok": False, "error": f"{exc} (nothing was sent)"}, status_code=400
            )
        except (TypeError, ValueError) as exc:
            return JSONResponse(
                {"ok": False, "error": f"{exc} (nothing was sent)"}, status_code=400
            )
        except RequestRefused as exc:
            return JSONResponse({"ok": False, "error": str(exc), "code": exc.code}, status_code=409)
        except PlcError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=503)
        log.info("dashboard_write", **{k.replace(".", "_"): v for k, v in values.items()})
        return JSONResponse({"ok": True, "written": values})

    return Starlette(routes=[
        Route("/", index), Route("/api/tags", tags), Route("/api/state", api_state),
        Route("/api/stream", stream), Route("/api/write", write, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ])  # fmt: skip


class _Server(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Any:
        # The lab's CLIs own SIGINT/SIGTERM and stop every part in order.
        yield


class Dashboard:
    """The dashboard as one object: ``async with Dashboard(plc, port=0) as d: print(d.url)``."""

    def __init__(
        self, plc: TagClient, *, host: str = "127.0.0.1", port: int = 8080, poll_hz: float = 5.0
    ) -> None:
        self.plc = plc
        self.state = LiveState(plc, poll_hz=poll_hz)
        self.app = build_app(plc, self.state)
        self._server = uvicorn.Server(
            uvicorn.Config(
                self.app,
                host=host,
                port=port,
                log_level="warning",
                lifespan="off",
                timeout_graceful_shutdown=1,
            )
        )
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[Any]] = []
        self.host = host
        self.port = port

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    async def start(self) -> None:
        self._tasks.append(asyncio.create_task(self.state.run(self._stop), name="dashboard-poll"))
        self._tasks.append(asyncio.create_task(self._server.serve(), name="dashboard-http"))
        for _ in range(200):
            if self._server.started:
                break
            if self._tasks[1].done():
                await self.close()
                raise OSError(f"dashboard could not listen on {self.host}:{self.port}")
            await asyncio.sleep(0.025)
        sock = self._server.servers[0].sockets[0]
        self.port = int(sock.getsockname()[1])
        log.info("dashboard_started", url=self.url)

    async def wait(self) -> None:
        await asyncio.gather(*self._tasks)

    async def close(self) -> None:
        self._stop.set()
        self._server.should_exit = True
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, SystemExit):
                await asyncio.wait_for(t, timeout=5)
        self._tasks.clear()
        await self.plc.close()

    async def __aenter__(self) -> Dashboard:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
